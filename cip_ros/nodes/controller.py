"""controller: the swappable ILQR / integral SMC balancing controller.

``controller_type`` selects the law; ``alpha``, ``k_sw``, ``q_diag``, ``r`` and ``model.*``
are its design, made at start and on every accepted change and published as the
parameters ``gains.k`` (ILQR, eq. 14) and ``gains.c`` (sliding surface, eq. 13). A change on
a running loop is bumpless (cip_ros.core.controllers.transferred); one whose transfer
cannot be computed is refused and the old controller runs on.

Safety (cip_ros.core.safety.ArmingSupervisor; docs/safety.md): it commands only while
armed, and says so on ``controller/armed``. It trips on a fall, a stopping point beyond
the soft limits, a stale state (real time), a device that stopped following the stepper
commands (``device/armed`` false) and, with ``safety.stop_on_record_loss``, a recorder
that cannot write. ``~/arm`` re-arms only from a safe state; ``~/disarm`` stops.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Bool
from std_srvs.srv import Trigger

from cip_ros.core.config import Config
from cip_ros.core.controllers import (
    IntegralLqr,
    IntegralSlidingMode,
    make_controller,
    transferred,
)
from cip_ros.core.design import design_configuration, SlidingSurfaceDesign
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import PlantState
from cip_ros.core.safety import (
    ArmingLimits,
    ArmingSupervisor,
    ArmState,
    Watchdog,
)
from cip_ros.graph.topics import (
    ARM,
    ARMED,
    COMMAND,
    DEVICE_ARMED,
    DIAGNOSTICS,
    DISARM,
    STATE_ESTIMATE,
    SURFACE,
)
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.diagnostics import NodeStatus
from cip_ros.ros.parameters import COMPUTED_PARAMETERS
from cip_ros.ros.replies import SampleReplies
from cip_ros.ros.spin import spin_nodes

Law = IntegralLqr | IntegralSlidingMode
GAINS = tuple((name, [0.0] * 5) for name in COMPUTED_PARAMETERS)
STALE_CHECK_PERIOD_S = 0.02
"""How often the real-time state watchdog looks (s)."""
RECORDER_STATUS = 'recorder: bag'


class Setup(NamedTuple):
    """What a configuration of the controller needs, built before it is accepted."""

    law: Law
    design_key: tuple[Any, ...]
    limits: ArmingLimits
    surface: SlidingSurfaceDesign
    """The design of the configuration (its LQR gain serves the ILQR): made once."""


class ControllerNode(CipNode):
    """Runs the core controller once per state estimate, while armed."""

    NAME = 'controller'
    CHAIN_PLACE = 3
    TASK = 'balance'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._last_state: PlantState | None = None
        self._last_command = 0.0
        self.law: Law | None = None
        self.params = self.declare_config(self._prepare, self._apply, computed=GAINS)
        config, setup = self.params.config, self.params.prepared
        self.supervisor = ArmingSupervisor(setup.limits)
        self.dropped_samples = 0
        self._arm_on_start = config.safety.arm_on_start
        self._state_watchdog = Watchdog(config.safety.state_timeout_s)
        self.replies = SampleReplies(self._send, self.sample_done)
        self._state_in = conv.StateIn()
        self._command_out = conv.AccelOut()
        self.set_input_limits(config)
        self.pub = self.publisher(COMMAND)
        self.surface_pub = self.publisher(SURFACE)
        self._surface_out = conv.SurfaceOut()
        self.armed_pub = self.publisher(ARMED)
        self.subscribe(STATE_ESTIMATE, self._on_state, raw=True)
        self.subscribe(DEVICE_ARMED, self._on_device_armed)
        self.serve(ARM, self._on_arm)
        self.serve(DISARM, self._on_disarm)
        if config.safety.stop_on_record_loss:
            self.subscribe(DIAGNOSTICS, self._on_diagnostics)
        self.start_diagnostics(config.diagnostics_period_s)
        self._last_look_ns = time.monotonic_ns()
        if self.realtime:
            self.every(STALE_CHECK_PERIOD_S, self._look_for_stale_state)
        self._apply(config, setup)
        self.armed_pub.publish(conv.armed_to_msg(False))

    # Parameters ----------------------------------------------------------------------
    def _prepare(self, config: Config) -> Setup:
        """Design, bumpless transfer and limits of a configuration; raises to reject it."""
        key = (config.controller, config.model, config.dt_s)
        limits = ArmingLimits.from_config(config.safety, config.stepper.max_acceleration_m_s2)
        if self.law is not None:
            refusal = self.supervisor.refusal(limits, self._last_state)
            if refusal is not None:
                raise ConfigError(refusal)
        if self.law is not None and key == self.params.prepared.design_key:
            return self.params.prepared._replace(limits=limits)
        surface = design_configuration(config.model, config.controller)
        state = self._last_state if self.law is not None else None
        law = transferred(config.controller.controller_type, config.model, config.controller,
                          config.dt_s, state, self._last_command, surface)
        return Setup(law, key, limits, surface)

    def _apply(self, config: Config, setup: Setup) -> None:
        self.supervisor.set_limits(setup.limits)
        self.set_input_limits(config)
        last = self._state_watchdog.last_ns
        self._state_watchdog = Watchdog(config.safety.state_timeout_s)
        self._state_watchdog.last_ns = last
        if setup.law is self.law:
            return
        self.law = setup.law
        gains = setup.surface.gains
        self.params.publish_computed(gains)
        self.get_logger().info(
            f'{config.controller.controller_type} designed: k = '
            f'{[round(v, 4) for v in gains["gains.k"]]}, c = '
            f'{[round(v, 4) for v in gains["gains.c"]]}, alpha = '
            f'{config.controller.alpha}')

    # Per sample ----------------------------------------------------------------------
    def _on_state(self, data: bytes) -> None:
        try:
            stamp_ns, state = self._state_in.read(data)
            self.replies.check(stamp_ns)
            self.check_input_time(stamp_ns)
        except MessageError as err:
            self.log.reject('state estimate', err)
            return
        supervisor = self.supervisor
        if self.replies.repeat(stamp_ns, send=supervisor.armed):
            return
        if self.realtime:
            self._state_watchdog.feed(time.monotonic_ns())
        self._last_state = state
        if not supervisor.armed:
            if self._arm_on_start:
                self._arm_on_first_state(state)
            if not supervisor.armed:
                self.dropped_samples += 1
                return
        if not supervisor.check(state):
            self._tripped()
            return
        assert self.law is not None
        out = self.law.step(state)
        u = out.acceleration_m_s2
        if not math.isfinite(u):
            self._tripped(f'controller output {u!r} m/s^2 is not finite')
            return
        self._last_command = u
        if self.surface_pub.get_subscription_count():
            self.surface_pub.publish(self._surface_out.write(out, stamp_ns))
        self.replies.answer(stamp_ns, self._command_out.write(u, stamp_ns))

    def _send(self, messages: tuple[bytes, ...]) -> None:
        self.pub.publish(messages[0])

    # Arming --------------------------------------------------------------------------
    def _arm_on_first_state(self, state: PlantState) -> None:
        self._arm_on_start = False
        ok, message = self.supervisor.arm(state, 0.0)
        if ok:
            self.get_logger().info('armed on the first state estimate')
            self._arm_state_changed()
        else:
            self.supervisor.reason = f'not armed on start: {message}'
            self.get_logger().warning(f'not armed on start ({message}); arm through '
                                      f'{self.resolve_service_name("~/arm")}')
            self.publish_status()

    def _tripped(self, reason: str | None = None) -> None:
        if reason is not None:  # else the supervisor tripped itself
            self.supervisor.trip(reason)
        self.get_logger().error(f'tripped: {self.supervisor.reason}; no commands until '
                                f're-armed through {self.resolve_service_name("~/arm")}')
        self._arm_state_changed()

    def _arm_state_changed(self) -> None:
        self.armed_pub.publish(conv.armed_to_msg(self.supervisor.armed))
        self.publish_status()

    def enter_safe_state(self, reason: str) -> None:
        """A fault trips the controller: no commands until re-armed."""
        self.supervisor.trip(reason)
        self._arm_state_changed()

    def _state_age_s(self) -> float:
        if self._last_state is None:
            return math.inf
        if not self.realtime:
            return 0.0  # lock-step: the loop waits, the newest state is current
        return self._state_watchdog.age_s(time.monotonic_ns())

    def _look_for_stale_state(self) -> None:
        now = time.monotonic_ns()
        late = now - self._last_look_ns > 2 * int(STALE_CHECK_PERIOD_S * 1e9)
        self._last_look_ns = now
        if late:
            return  # this process did not run: states queued meanwhile come first
        supervisor = self.supervisor
        if supervisor.armed and not supervisor.check_fresh(self._state_age_s()):
            self._tripped()

    def _on_device_armed(self, msg: Bool) -> None:
        if not conv.msg_to_armed(msg) and self.supervisor.armed:
            self._tripped('the device stopped following the stepper commands (device/armed '
                          'false): the cart is not where the loop thinks')

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        try:
            reports = conv.msg_to_health(msg)
        except MessageError as err:
            self.log.reject('diagnostics', err)
            return
        for report in reports:
            if report.name == RECORDER_STATUS and report.level is Health.ERROR and \
                    self.supervisor.armed:
                self._tripped(f'the recorder cannot write ({report.message}) and '
                              f'safety.stop_on_record_loss is true')

    def _on_arm(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        supervisor = self.supervisor
        was_armed = supervisor.armed
        if self.fault is not None:
            return conv.fill_trigger(response, False, f'cannot arm: the node has a fault: '
                                                      f'{self.fault}')
        ok, message = supervisor.arm(self._last_state, self._state_age_s())
        if ok and not was_armed:
            config, setup = self.params.config, self.params.prepared
            # A fresh integral state, as at start: the law's design stays.
            self.law = make_controller(config.controller.controller_type, config.model,
                                       config.controller, config.dt_s, setup.surface)
            self.params.prepared = self.params.prepared._replace(law=self.law)
            self.replies.forget()
            self.get_logger().info('armed on request')
            self._arm_state_changed()
        elif not ok:
            self.get_logger().warning(f'arm request refused: {message}')
        return conv.fill_trigger(response, ok, message)

    def _on_disarm(self, request: Trigger.Request,
                   response: Trigger.Response) -> Trigger.Response:
        supervisor = self.supervisor
        if supervisor.state is ArmState.TRIPPED:
            return conv.fill_trigger(response, True, f'already tripped: {supervisor.reason}')
        was_armed = supervisor.armed
        supervisor.disarm('disarmed on request')
        if was_armed:
            self.get_logger().warning('disarmed on request: no commands until re-armed')
            self._arm_state_changed()
        return conv.fill_trigger(response, True, 'disarmed')

    # Diagnostics ---------------------------------------------------------------------
    def health(self) -> NodeStatus:
        """Armed OK, disarmed WARN, tripped ERROR, with the reason."""
        level, message, values = self.supervisor.status()
        age = self._state_age_s()
        return level, message, [
            *values, ('dropped_samples', self.dropped_samples),
            ('state_age_ms', age * 1e3 if self.realtime else 'n/a'),
            ('controller_type', self.params.config.controller.controller_type)]


def main(args: list[str] | None = None) -> int:
    """Run the controller."""
    return spin_nodes([ControllerNode], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
