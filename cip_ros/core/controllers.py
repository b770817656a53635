"""The two balancing controllers: integral LQR (eq. 21) and integral SMC (eq. 17).

Both keep the integral of the cart position (the fifth augmented state, eq. 2) at
the sample rate, so the estimator only supplies the four physical states.
"""

from __future__ import annotations

import math
from typing import Protocol

from cip_ros.core.config import ControllerConfig, PhysicalParameters
from cip_ros.core.design import (
    design_ilqr,
    design_sliding_surface,
    IlqrDesign,
    SlidingSurfaceDesign,
)
from cip_ros.core.errors import ConfigError, DesignError, MessageError
from cip_ros.core.records import ControlCommand, PlantState


def sgn(s: float) -> float:
    """Signum as the paper defines it: 1, 0 or -1 (eq. 16)."""
    if s > 0.0:
        return 1.0
    if s < 0.0:
        return -1.0
    return 0.0


class Controller(Protocol):
    """What the loop needs of a controller."""

    integral_m_s: float

    def step(self, state: PlantState) -> ControlCommand:
        """Advance the integral state by one sample and return the command."""

    def align_integral(self, state: PlantState, acceleration_m_s2: float) -> None:
        """Set the integral state so that ``output(state)`` equals the given command."""

    def output(self, state: PlantState, integral_m_s: float) -> float:
        """Control law at a state and integral state, without side effects (m/s^2)."""


def _check_state(state: PlantState) -> None:
    # A sum is finite only if every term is (NaN and inf propagate); one call, not four.
    if not math.isfinite(state[0] + state[1] + state[2] + state[3]):
        raise MessageError(f'state estimate {tuple(state)} is not finite')


class IntegralLqr:
    """u = -k x_g, eq. (21), with k from eqs. (14)-(15).

    ``design``: the gain designed already for ``model`` and ``tuning`` (else designed here).
    """

    def __init__(self, model: PhysicalParameters, tuning: ControllerConfig,
                 dt_s: float, design: IlqrDesign | None = None) -> None:
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        self.design = design_ilqr(model, tuning) if design is None else design
        self._k = tuple(float(v) for v in self.design.k)
        self.dt_s = dt_s
        self.integral_m_s = 0.0

    def output(self, state: PlantState, integral_m_s: float) -> float:
        """Eq. (21) at ``state`` and ``integral_m_s``."""
        k = self._k
        return -(k[0] * state[0] + k[1] * state[1] + k[2] * state[2] + k[3] * state[3]
                 + k[4] * integral_m_s)

    def step(self, state: PlantState) -> ControlCommand:
        """Integrate the cart position one sample, then apply eq. (21)."""
        _check_state(state)
        self.integral_m_s += state[0] * self.dt_s
        return ControlCommand(self.output(state, self.integral_m_s), math.nan,
                              self.integral_m_s)

    def align_integral(self, state: PlantState, acceleration_m_s2: float) -> None:
        """Bumpless transfer: solve eq. (21) for the integral state."""
        k = self._k
        rest = k[0] * state[0] + k[1] * state[1] + k[2] * state[2] + k[3] * state[3]
        self.integral_m_s = (-acceleration_m_s2 - rest) / k[4]


class IntegralSlidingMode:
    """u = -(c b_g)^-1 (c A_g x_g + k_sw |s|^alpha sgn(s)), eq. (17), s = c x_g.

    ``design``: the surface designed already for ``model`` and ``tuning`` (else designed
    here).
    """

    def __init__(self, model: PhysicalParameters, tuning: ControllerConfig,
                 dt_s: float, design: SlidingSurfaceDesign | None = None) -> None:
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        self.design = design_sliding_surface(model, tuning) if design is None else design
        self._c = tuple(float(v) for v in self.design.c)
        self._ca = tuple(float(v) for v in self.design.c_a)
        self._inv_cb = 1.0 / self.design.c_b
        self.k_sw = tuning.k_sw
        self.alpha = tuning.alpha
        self.dt_s = dt_s
        self.integral_m_s = 0.0

    def sliding_variable(self, state: PlantState, integral_m_s: float) -> float:
        """S = c x_g, eq. (8)."""
        c = self._c
        return (c[0] * state[0] + c[1] * state[1] + c[2] * state[2] + c[3] * state[3]
                + c[4] * integral_m_s)

    def _law(self, state: PlantState, s: float) -> float:
        ca = self._ca
        # c A_g has a zero fifth entry (A_g's last column is zero): no integral term.
        equivalent = ca[0] * state[0] + ca[1] * state[1] + ca[2] * state[2] + ca[3] * state[3]
        reaching: float = self.k_sw * abs(s) ** self.alpha * sgn(s)
        return -self._inv_cb * (equivalent + reaching)

    def output(self, state: PlantState, integral_m_s: float) -> float:
        """Eq. (17) at ``state`` and ``integral_m_s``."""
        return self._law(state, self.sliding_variable(state, integral_m_s))

    def step(self, state: PlantState) -> ControlCommand:
        """Integrate the cart position one sample, then apply eq. (17)."""
        _check_state(state)
        self.integral_m_s += state[0] * self.dt_s
        s = self.sliding_variable(state, self.integral_m_s)
        return ControlCommand(self._law(state, s), s, self.integral_m_s)

    def align_integral(self, state: PlantState, acceleration_m_s2: float) -> None:
        """Bumpless transfer: solve eq. (17) for s, then s = c x_g for the integral."""
        ca, c = self._ca, self._c
        equivalent = ca[0] * state[0] + ca[1] * state[1] + ca[2] * state[2] + ca[3] * state[3]
        reaching = -acceleration_m_s2 / self._inv_cb - equivalent
        s = sgn(reaching) * (abs(reaching) / self.k_sw) ** (1.0 / self.alpha)
        physical = c[0] * state[0] + c[1] * state[1] + c[2] * state[2] + c[3] * state[3]
        self.integral_m_s = (s - physical) / c[4]


def make_controller(controller_type: str, model: PhysicalParameters,
                    tuning: ControllerConfig, dt_s: float,
                    surface: SlidingSurfaceDesign | None = None
                    ) -> IntegralLqr | IntegralSlidingMode:
    """Build the controller named by ``controller_type`` ('ilqr' or 'smc').

    ``surface``: the design of ``model`` and ``tuning`` made already (its LQR gain serves
    the ILQR); None: designed here.
    """
    if controller_type == 'ilqr':
        return IntegralLqr(model, tuning, dt_s, None if surface is None else surface.lqr)
    if controller_type == 'smc':
        return IntegralSlidingMode(model, tuning, dt_s, surface)
    raise ConfigError(f'controller_type = {controller_type!r} is not one of ilqr, smc')


def transferred(controller_type: str, model: PhysicalParameters, tuning: ControllerConfig,
                dt_s: float, state: PlantState | None, command_m_s2: float,
                surface: SlidingSurfaceDesign | None = None
                ) -> IntegralLqr | IntegralSlidingMode:
    """A new controller that takes over without a jump (bumpless transfer).

    Its integral state is solved for so that its first command at ``state`` equals
    ``command_m_s2``, the last one sent (``state`` None: a fresh start). Raises DesignError
    when no finite integral state does that (an overflow, a zero integral gain), so a change
    that cannot be transferred is refused before it takes effect.
    """
    law = make_controller(controller_type, model, tuning, dt_s, surface)
    if state is None:
        return law
    try:
        law.align_integral(state, command_m_s2)
        u = law.output(state, law.integral_m_s)
    except (ArithmeticError, ValueError) as err:
        raise DesignError(f'the bumpless transfer to this design fails: {err}') from err
    if not (math.isfinite(law.integral_m_s) and math.isfinite(u)):
        raise DesignError(f'the bumpless transfer to this design gives an integral state of '
                          f'{law.integral_m_s!r} m s and u = {u!r} m/s^2')
    return law
