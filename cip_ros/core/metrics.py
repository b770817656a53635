"""Performance indices of the paper (eqs. 22-24) and step-response figures."""

from __future__ import annotations

from dataclasses import asdict, dataclass
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import trapezoid

from cip_ros.core.errors import ConfigError


@dataclass(frozen=True)
class Metrics:
    """Indices over a time window [start_s, end_s].

    Attributes
    ----------
    iae_x : float
        Integral of |x - x_d| (m s), eq. (22).
    iae_theta : float
        Integral of |theta - theta_d| (rad s), eq. (23).
    iac : float
        Integral of |u| (m/s), eq. (24).
    peak_cart_m : float
        Largest |x - x_d| in the window (m).
    peak_angle_rad : float
        Largest |theta - theta_d| in the window (rad).
    settling_time_x_s, settling_time_theta_s : float
        Time from ``start_s`` after which the error stays inside its band
        (``inf`` if it has not settled by ``end_s``).
    steady_x_min_m, steady_x_max_m, steady_theta_min_rad, steady_theta_max_rad : float
        Range of the error over the last ``steady_window_s`` of the window.
    """

    start_s: float
    end_s: float
    iae_x: float
    iae_theta: float
    iac: float
    peak_cart_m: float
    peak_angle_rad: float
    settling_time_x_s: float
    settling_time_theta_s: float
    steady_x_min_m: float
    steady_x_max_m: float
    steady_theta_min_rad: float
    steady_theta_max_rad: float

    def as_dict(self) -> dict[str, float]:
        """Plain mapping for JSON and CSV (``inf`` stays a float)."""
        return asdict(self)


def settling_time(t: NDArray[np.float64], error: NDArray[np.float64], band: float) -> float:
    """Time from t[0] after which |error| <= band for good; inf if it ends outside."""
    outside = np.flatnonzero(np.abs(error) > band)
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last == len(t) - 1:
        return math.inf
    return float(t[last + 1] - t[0])


def compute_metrics(t: ArrayLike, x: ArrayLike, theta: ArrayLike, u: ArrayLike, *,
                    start_s: float | None = None, end_s: float | None = None,
                    x_ref_m: float = 0.0, theta_ref_rad: float = 0.0,
                    x_band_m: float = 0.005, theta_band_rad: float = 0.005,
                    steady_window_s: float = 10.0) -> Metrics:
    """IAE_x, IAE_theta, IAC and response figures of sampled signals.

    Integrals use the trapezoidal rule over the samples inside the window.

    Raises
    ------
    ConfigError
        If the arrays differ in length, hold non-finite values, or the window
        contains fewer than two samples.
    """
    t_a = np.asarray(t, dtype=float)
    sig = [np.asarray(v, dtype=float) for v in (x, theta, u)]
    if any(s.shape != t_a.shape for s in sig) or t_a.ndim != 1:
        raise ConfigError(f'signals must be 1-D and as long as t ({t_a.shape}); got '
                          f'{[s.shape for s in sig]}')
    lo = t_a[0] if start_s is None else start_s
    hi = t_a[-1] if end_s is None else end_s
    mask = (t_a >= lo - 1e-9) & (t_a <= hi + 1e-9)
    if int(mask.sum()) < 2:
        raise ConfigError(f'metrics window [{lo}, {hi}] s holds {int(mask.sum())} samples; '
                          f'it needs at least 2')
    tw = t_a[mask]
    ex, eth, uw = sig[0][mask] - x_ref_m, sig[1][mask] - theta_ref_rad, sig[2][mask]
    for name, s in (('x', ex), ('theta', eth), ('u', uw)):
        if not np.all(np.isfinite(s)):
            raise ConfigError(f'signal {name} holds non-finite values in the window')
    steady = tw >= tw[-1] - steady_window_s
    return Metrics(
        start_s=float(tw[0]), end_s=float(tw[-1]),
        iae_x=float(trapezoid(np.abs(ex), tw)),
        iae_theta=float(trapezoid(np.abs(eth), tw)),
        iac=float(trapezoid(np.abs(uw), tw)),
        peak_cart_m=float(np.max(np.abs(ex))),
        peak_angle_rad=float(np.max(np.abs(eth))),
        settling_time_x_s=settling_time(tw, ex, x_band_m),
        settling_time_theta_s=settling_time(tw, eth, theta_band_rad),
        steady_x_min_m=float(ex[steady].min()), steady_x_max_m=float(ex[steady].max()),
        steady_theta_min_rad=float(eth[steady].min()),
        steady_theta_max_rad=float(eth[steady].max()),
    )
