"""controller: the swappable ILQR / integral SMC balancing controller.

``controller_type`` selects the law; ``alpha``, ``k_sw``, ``q_diag``, ``r`` and the
``model.*`` parameters are its design. Gains are designed at start and again on
every accepted change, and published as the parameters ``gains.k`` (ILQR, eq. 14)
and ``gains.c`` (sliding surface, eq. 13). A change on a running loop is bumpless:
the new controller's integral state is set so that its first command equals the
last one sent.

Safety (cip_ros.core.safety.ArmingSupervisor): the controller commands only while
armed. It trips (disarms, latched) when the estimated |theta| exceeds
``safety.fall_angle_rad``, when the cart's stopping point leaves
+-``safety.soft_limit_m``, or, on a wall clock, when no state estimate has come for
``safety.state_timeout_s``; it then publishes no command and the stepper driver's
watchdog ramps the cart to a stop. ``~/arm`` (std_srvs/Trigger) re-arms, with a fresh
integral state, only from a safe state and otherwise says why not; ``~/disarm``
stops commanding on request. With ``safety.arm_on_start`` it arms on the first state
estimate if that state is safe.
"""

from __future__ import annotations

import math
import time
from typing import Any

from geometry_msgs.msg import AccelStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.controllers import IntegralLqr, IntegralSlidingMode, make_controller
from cip_ros.core.design import design_sliding_surface
from cip_ros.core.errors import DesignError, MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import PlantState
from cip_ros.core.safety import (
    ArmingLimits,
    ArmingSupervisor,
    ArmState,
    check_sample_age,
    check_stamp_order,
    safety_specs,
    Watchdog,
)
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    LOOP_SUBSCRIBER_QOS,
    NodeParameters,
    route_core_logging,
    spin_nodes,
    STEADY_CLOCK,
    ThrottledLog,
    uses_sim_time,
)
from cip_ros.nodes.diagnostics import LoopMonitor, NodeDiagnostics, NodeStatus
from cip_ros.topics import ARM, COMMAND, DISARM, STATE_ESTIMATE

GAINS = (('gains.k', [0.0] * 5), ('gains.c', [0.0] * 5))
SAFETY = safety_specs('safety.fall_angle_rad', 'safety.arm_angle_rad', 'safety.arm_rate_rad_s',
                      'safety.arm_speed_m_s', 'safety.arm_on_start', 'safety.state_timeout_s',
                      'safety.soft_limit_m', 'safety.max_input_age_s', 'diagnostics_period_s')
READ_ONLY = ('sample_rate_hz', 'diagnostics_period_s', 'safety.arm_on_start')
STALE_CHECK_PERIOD_S = 0.02
"""How often the wall-clock state watchdog looks (s)."""


def _limits(config: Config, values: dict[str, Any]) -> ArmingLimits:
    # The stepper's acceleration limit is the braking deceleration of the rail check.
    return ArmingLimits.from_values(values, config.stepper.max_acceleration_m_s2)


class ControllerNode(Node):
    """Runs the core controller once per state estimate, while armed."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('controller', namespace=kwargs.pop('namespace', '/cip'), **kwargs)
        route_core_logging(self)
        self.log = ThrottledLog(self)
        self.params = NodeParameters(self, ('top', 'controller', 'model', 'stepper'), SAFETY,
                                     check=self._check, on_change=self._reconfigure,
                                     computed=GAINS, read_only=READ_ONLY)
        config, values = self.params.config, self.params.values
        self.controller = self._build(config)
        self._designed_for = (config.controller, config.model)
        self.supervisor = ArmingSupervisor(_limits(config, values))
        self.wall_clock = not uses_sim_time(self)
        self.monitor = LoopMonitor(self.wall_clock)
        self.dropped_samples = 0
        self._arm_on_start = bool(values['safety.arm_on_start'])
        self._max_age_ns = int(round(values['safety.max_input_age_s'] * 1e9))
        self._state_watchdog = Watchdog(values['safety.state_timeout_s'])
        self._last_state: PlantState | None = None
        self._last_state_stamp_ns = -1
        self._last_command = 0.0
        self._last_command_stamp_ns = -1
        self._last_msg: AccelStamped | None = None
        self.pub = self.create_publisher(AccelStamped, COMMAND.name, LOOP_PUBLISHER_QOS)
        self.create_subscription(JointState, STATE_ESTIMATE.name, self._on_state,
                                 LOOP_SUBSCRIBER_QOS)
        self.create_service(Trigger, ARM.name, self._on_arm)
        self.create_service(Trigger, DISARM.name, self._on_disarm)
        self.diagnostics = NodeDiagnostics(self, values['diagnostics_period_s'], self.monitor,
                                           self._health)
        self._last_check_ns = time.monotonic_ns()
        if self.wall_clock:
            self.create_timer(STALE_CHECK_PERIOD_S, self._check_stale, clock=STEADY_CLOCK)

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        # Designs both: the sliding surface needs the LQR gain, and a switch of
        # controller_type must not meet an undesignable law.
        tuning = config.controller
        try:
            design_sliding_surface(config.model, tuning)
        except DesignError as err:
            raise DesignError(f'no design for q_diag = {list(tuning.q_diag)}, r = {tuning.r} '
                              f'with this model.*: {err}') from err
        _limits(config, values)

    def _build(self, config: Config) -> IntegralLqr | IntegralSlidingMode:
        controller = make_controller(config.controller.controller_type, config.model,
                                     config.controller, config.dt_s)
        surface = design_sliding_surface(config.model, config.controller)
        self.params.publish_computed({'gains.k': [float(v) for v in surface.lqr.k],
                                      'gains.c': [float(v) for v in surface.c]})
        self.get_logger().info(
            f'{config.controller.controller_type} designed: k = '
            f'{[round(float(v), 4) for v in surface.lqr.k]}, c = '
            f'{[round(float(v), 4) for v in surface.c]}, alpha = {config.controller.alpha}')
        return controller

    def _reconfigure(self, config: Config, values: dict[str, Any]) -> None:
        self.supervisor.set_limits(_limits(config, values))
        self._max_age_ns = int(round(values['safety.max_input_age_s'] * 1e9))
        last = self._state_watchdog.last_ns
        self._state_watchdog = Watchdog(values['safety.state_timeout_s'])
        self._state_watchdog.last_ns = last
        if (config.controller, config.model) == self._designed_for:
            return
        controller = self._build(config)
        if self._last_state is not None:
            controller.align_integral(self._last_state, self._last_command)
        self.controller = controller
        self._designed_for = (config.controller, config.model)

    # Per sample ----------------------------------------------------------------------
    def _on_state(self, msg: JointState) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        try:
            state = conv.msg_to_state(msg)
            check_stamp_order(stamp_ns, self._last_state_stamp_ns)
            if self.wall_clock:
                check_sample_age(stamp_ns, time.time_ns(), self._max_age_ns)
        except MessageError as err:
            self.log.reject('state estimate', err)
            return
        supervisor = self.supervisor
        if stamp_ns == self._last_command_stamp_ns:
            if supervisor.armed and self._last_msg is not None:
                self.pub.publish(self._last_msg)  # a resent sample: repeat, do not re-integrate
            return
        if self.wall_clock:
            self._state_watchdog.feed(time.monotonic_ns())
        self._last_state = state
        self._last_state_stamp_ns = stamp_ns
        if not supervisor.armed:
            if self._arm_on_start:
                self._arm_on_first_state(state)
            if not supervisor.armed:
                self.dropped_samples += 1
                return
        if not supervisor.check(state):
            self._on_trip()
            return
        command = self.controller.step(state)
        u = command.acceleration_m_s2
        if not math.isfinite(u):
            supervisor.trip(f'controller output {u!r} m/s^2 is not finite')
            self._on_trip()
            return
        self._last_command = u
        self._last_command_stamp_ns = stamp_ns
        self._last_msg = conv.accel_to_msg(u, msg.header.stamp, self._last_msg)
        self.pub.publish(self._last_msg)
        self.monitor.output(stamp_ns)

    # Arming --------------------------------------------------------------------------
    def _arm_on_first_state(self, state: PlantState) -> None:
        self._arm_on_start = False
        ok, message = self.supervisor.arm(state, 0.0)
        if ok:
            self.get_logger().info('armed on the first state estimate')
        else:
            self.supervisor.reason = f'not armed on start: {message}'
            self.get_logger().warning(f'not armed on start ({message}); arm through '
                                      f'{self.resolve_service_name(ARM.name)}')
        self.diagnostics.publish()

    def _on_trip(self) -> None:
        self.get_logger().error(f'tripped: {self.supervisor.reason}; no commands until '
                                f're-armed through {self.resolve_service_name(ARM.name)}')
        self.diagnostics.publish()

    def _state_age_s(self) -> float:
        if self._last_state is None:
            return math.inf
        if not self.wall_clock:
            return 0.0  # lock-step: the loop waits, the newest state is current
        return self._state_watchdog.age_s(time.monotonic_ns())

    def _check_stale(self) -> None:
        now = time.monotonic_ns()
        stalled = now - self._last_check_ns > 2 * int(STALE_CHECK_PERIOD_S * 1e9)
        self._last_check_ns = now
        if stalled:
            return  # this process did not run: states queued meanwhile come first
        supervisor = self.supervisor
        if supervisor.armed and not supervisor.check_fresh(self._state_age_s()):
            self._on_trip()

    def _on_arm(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        supervisor = self.supervisor
        was_armed = supervisor.armed
        ok, message = supervisor.arm(self._last_state, self._state_age_s())
        if ok and not was_armed:
            config = self.params.config
            # A fresh integral state, as at start.
            self.controller = make_controller(config.controller.controller_type, config.model,
                                              config.controller, config.dt_s)
            self._last_command_stamp_ns = -1
            self.get_logger().info('armed on request')
            self.diagnostics.publish()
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
            self.diagnostics.publish()
        return conv.fill_trigger(response, True, 'disarmed')

    # Diagnostics ---------------------------------------------------------------------
    def _health(self) -> NodeStatus:
        supervisor = self.supervisor
        level = {ArmState.ARMED: Health.OK, ArmState.DISARMED: Health.WARN,
                 ArmState.TRIPPED: Health.ERROR}[supervisor.state]
        message = supervisor.state.value if supervisor.armed else \
            f'{supervisor.state.value}: {supervisor.reason}'
        age = self._state_age_s()
        return level, message, [
            ('armed', supervisor.armed), ('state', supervisor.state.value),
            ('reason', supervisor.reason), ('trips', supervisor.trips),
            ('arms', supervisor.arms), ('rejected_messages', self.log.rejected),
            ('dropped_samples', self.dropped_samples),
            ('state_age_ms', age * 1e3 if self.wall_clock else 'n/a'),
            ('controller_type', self.params.config.controller.controller_type)]


def main(args: list[str] | None = None) -> int:
    """Run the controller."""
    return spin_nodes([ControllerNode], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
