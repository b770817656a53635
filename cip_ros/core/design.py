"""Gain design: integral LQR (eqs. 14-15) and the sliding surface of eq. (13)."""

from __future__ import annotations

from dataclasses import dataclass
import logging

import control
import numpy as np
from numpy.typing import NDArray

from cip_ros.core.config import ControllerConfig, PhysicalParameters
from cip_ros.core.errors import DesignError
from cip_ros.core.model import augmented_model

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class IlqrDesign:
    """Integral LQR design on the augmented model.

    Attributes
    ----------
    a_g, b_g : ndarray (5, 5), (5, 1)
        Augmented model, eqs. (3)-(4).
    k : ndarray (5,)
        State feedback, k = R^-1 b_g^T P, eq. (14).
    p : ndarray (5, 5)
        Stabilising solution of the ARE (15).
    closed_loop_poles : ndarray (5,)
        Eigenvalues of A_g - b_g k (1/s).
    riccati_residual : float
        Largest absolute entry of the left side of eq. (15) at P.
    """

    a_g: NDArray[np.float64]
    b_g: NDArray[np.float64]
    k: NDArray[np.float64]
    p: NDArray[np.float64]
    closed_loop_poles: NDArray[np.complex128]
    riccati_residual: float


@dataclass(frozen=True)
class SlidingSurfaceDesign:
    """Sliding surface s = c x_g from eq. (13), c = [k 1] [A_g b_g]^+.

    [A_g b_g] is 5x6 with the null vector e_5 (A_g's last column is zero), so the
    pseudo-inverse reproduces [k 1] except in the fifth entry: c b_g = 1 holds,
    and c A_g equals k with its integral gain set to zero. ``residual`` is
    c A_g - k, which is (0, 0, 0, 0, -k_5). The sliding dynamics of eq. (12) are
    therefore not A_g - b_g k but (I - b_g (c b_g)^-1 c) A_g on the surface s = 0:
    one eigenvalue is 0 (the direction off the surface, governed by the reaching
    law) and the other four are ``sliding_poles``. The integral action reaches
    the cart through the surface itself (c_5 != 0), not through c A_g.
    """

    lqr: IlqrDesign
    c: NDArray[np.float64]
    c_b: float
    c_a: NDArray[np.float64]
    residual: NDArray[np.float64]
    sliding_poles: NDArray[np.complex128]

    @property
    def gains(self) -> dict[str, list[float]]:
        """The design as the controller publishes it: ``gains.k`` (eq. 14), ``gains.c``."""
        return {'gains.k': [float(v) for v in self.lqr.k], 'gains.c': [float(v) for v in self.c]}


#: A pole counts as stable when its real part is below -STABILITY_MARGIN times the largest
#: pole magnitude (at least 1 1/s): see :func:`is_stable`.
STABILITY_MARGIN = 1e-9


def stability_bound(poles: NDArray[np.complex128]) -> float:
    """How far left of the imaginary axis every pole must lie (1/s)."""
    return STABILITY_MARGIN * max(1.0, float(np.max(np.abs(poles))))


def is_stable(poles: NDArray[np.complex128]) -> bool:
    """Whether every pole lies left of ``-stability_bound(poles)`` (False if any is NaN).

    A weight of 0 leaves a mode on the imaginary axis in exact arithmetic, and rounding
    puts it at +-1e-17: such a pole is not a stable one, whatever its computed sign,
    while a slow but real mode (1e-6 1/s beside 5 1/s) lies far outside the bound.
    """
    return bool(np.max(poles.real) < -stability_bound(poles))


def _poles(poles: NDArray[np.complex128]) -> str:
    """Poles for a one-line message, e.g. ``[-4.67+0.02j, 5.6e-20]`` (1/s)."""
    return '[' + ', '.join(f'{complex(p):.3g}'.replace('+0j', '') for p in poles) + ']'


def _one_line(err: Exception) -> str:
    return ' '.join(str(err).split())


def _check_stabilizable(a: NDArray[np.float64], b: NDArray[np.float64]) -> None:
    """PBH test on the eigenvalues with non-negative real part."""
    n = a.shape[0]
    for lam in np.linalg.eigvals(a):
        if lam.real >= -1e-12:
            rank = np.linalg.matrix_rank(np.hstack([a - lam * np.eye(n), b]), tol=1e-9)
            if rank < n:
                raise DesignError(f'(A_g, b_g) is not stabilizable: the mode at '
                                  f'{lam:.4g} 1/s cannot be moved (PBH rank {rank} < {n})')


def design_ilqr(model: PhysicalParameters, tuning: ControllerConfig) -> IlqrDesign:
    """Integral LQR gain from python-control's ``lqr`` (eqs. 14-15)."""
    a_g, b_g = augmented_model(model)
    _check_stabilizable(a_g, b_g)
    q = np.diag(tuning.q_diag)
    r = np.array([[tuning.r]])
    try:
        k, p, poles = control.lqr(a_g, b_g, q, r)
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as err:
        raise DesignError(f'LQR design failed for Q = diag{tuning.q_diag}, '
                          f'R = {tuning.r}: {_one_line(err)}') from err
    k = np.asarray(k, dtype=float).ravel()
    p = np.asarray(p, dtype=float)
    residual = a_g.T @ p + p @ a_g + q - p @ b_g @ np.linalg.inv(r) @ b_g.T @ p
    poles = np.asarray(poles)
    if not np.all(np.isfinite(k)) or not is_stable(poles):
        raise DesignError(f'LQR design is not stabilizing: closed-loop poles {_poles(poles)} '
                          f'(every real part must be below -{stability_bound(poles):.3g} 1/s)')
    return IlqrDesign(a_g, b_g, k, p, poles, float(np.max(np.abs(residual))))


def design_sliding_surface(model: PhysicalParameters,
                           tuning: ControllerConfig) -> SlidingSurfaceDesign:
    """Sliding surface c of eq. (13) from the ILQR gain k."""
    lqr = design_ilqr(model, tuning)
    a_g, b_g = lqr.a_g, lqr.b_g
    target = np.append(lqr.k, 1.0)
    c = target @ np.linalg.pinv(np.hstack([a_g, b_g]))
    c_b = float(c @ b_g[:, 0])
    if not abs(c_b) > 1e-9:
        raise DesignError(f'c b_g = {c_b:.3g} is zero: the reaching law (17) cannot be '
                          f'applied')
    c_a = c @ a_g
    gamma = np.eye(5) - np.outer(b_g[:, 0], c) / c_b
    eig = np.linalg.eigvals(gamma @ a_g)
    # Drop the eigenvalue of the off-surface direction (c is a left null vector).
    sliding = np.delete(eig, int(np.argmin(np.abs(eig))))
    if not is_stable(sliding):
        raise DesignError(f'sliding dynamics on s = 0 are not stable: poles {_poles(sliding)}')
    _LOG.debug('sliding surface c = %s, residual c A_g - k = %s', c, c_a - lqr.k)
    return SlidingSurfaceDesign(lqr, c, c_b, c_a, c_a - lqr.k, sliding)


def design_configuration(model: PhysicalParameters,
                         tuning: ControllerConfig) -> SlidingSurfaceDesign:
    """Both designs of a configuration, or a DesignError that names its weights.

    The sliding surface needs the LQR gain, so one design serves both laws: a later switch
    of ``controller_type`` never meets an undesignable law.
    """
    try:
        return design_sliding_surface(model, tuning)
    except DesignError as err:
        raise DesignError(f'no design for q_diag = {list(tuning.q_diag)}, r = {tuning.r} '
                          f'with this model.*: {err}') from err
