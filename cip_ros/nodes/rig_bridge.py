"""rig_bridge: the rig's serial device as a managed (lifecycle) node in place of plant_sim.

It publishes ``encoder/counts`` (raw counts, unwrapped, stamped with the sample's latch
time on the host's wall clock) for each STATE and sends one COMMAND for each
``stepper/command``. The session is ROS-free (``cip_ros.device.session.RigSession``,
docs/rig.md); this node maps it to transitions: configure opens ``rig.port``, IDENTIFY,
checks, CONFIG (FAILURE on a device of another version, tick or resolution); activate
ARMs on a fresh, fault-free STATE, then streams; deactivate DISARMs and waits for the
outputs off; cleanup closes the port; shutdown and the error path DISARM without waiting.
Real time only: ``mode: lockstep`` is refused (a rig has no /clock).

A lost device, a driver fault, an end stop or a cart that moves against the steps
(``encoder.cart_sign``, ``rig.direction_check_m``) while configured takes the error path
(the transition out returns ERROR, ``on_error`` closes the port: unconfigured) and says
so on /diagnostics; the cart stops on the device's own command timeout. A device reset
(spec 7.4) stops the stream (deactivate when active), runs the handshake again (7.1) and
leaves the bridge inactive, configured, saying so: arming again is the operator's act.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.task import Future
from rclpy.timer import Timer

from cip_ros.core.config import Config
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.records import EncoderCounts
from cip_ros.device.checks import device_limits
from cip_ros.device.errors import DeviceError
from cip_ros.device.protocol import Configure
from cip_ros.device.session import bridge_status, RigSession
from cip_ros.graph.topics import DEVICE_ARMED, ENCODER_COUNTS, JOINT_POSITIONS, STEPPER_COMMAND
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.diagnostics import NodeStatus
from cip_ros.ros.spin import spin_nodes

SUCCESS, FAILURE, ERROR = (TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE,
                           TransitionCallbackReturn.ERROR)
WATCH_PERIOD_S = 0.02
"""How often the link's own reports are looked at when no frame wakes the node (s)."""


class RigBridge(CipNode, LifecycleNode):
    """Owns the serial port; streams samples and commands while active."""

    NAME = 'rig_bridge'
    CHAIN_PLACE = 5
    TASK = 'device'
    USES_SIM_TIME_IN_LOCKSTEP = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.session: RigSession | None = None
        self.lifecycle = 'unconfigured'
        self.params = self.declare_config(self._prepare)  # read at every configure
        self.device_error: str | None = None
        self.after_reset: str | None = None  # the last reset's outcome, until an activate
        self.finished: Future[bool] = Future()
        """Done (False) once the error path has run: a composed rig process ends then."""
        self._drain_timer: Timer | None = None
        self._counts_out, self._stepper_in, self._positions_in = (
            conv.CountsOut(), conv.StepperIn(), conv.PositionsIn())
        self.counts_pub = self.publisher(ENCODER_COUNTS)
        self.device_armed_pub = self.publisher(DEVICE_ARMED)
        self._following = False  # what device/armed said last
        self.subscribe(STEPPER_COMMAND, self._on_command, raw=True)
        self.subscribe(JOINT_POSITIONS, self._on_position, raw=True)
        self.start_diagnostics(self.params.config.diagnostics_period_s)
        self.every(WATCH_PERIOD_S, self._drain)

    @staticmethod
    def _prepare(config: Config) -> Configure:
        if config.mode != 'realtime':
            raise ConfigError(f'mode = {config.mode}: a rig runs in real time only (it has no '
                              f'/clock); give mode:=realtime')
        return device_limits(config)

    # Lifecycle ------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Open the port, IDENTIFY, check the device, CONFIG."""
        config = self.params.config
        self.device_error = None
        session = RigSession(config)
        try:
            session.connect()
        except DeviceError as err:
            return self._refused('configure', str(err))
        self.session = session
        if self.diagnostics is not None:
            self.diagnostics.hardware_id = session.hardware_id()
        if config.rig.handoff == 'task':
            session.wake = self._schedule
        else:
            self._drain_timer = self.every(config.dt_s, self._drain)
        self.get_logger().info(f'configured: {session.hardware_id()}, CONFIG '
                               f'{tuple(session.limits[1:])}')
        self._log_events(session)
        self.lifecycle = 'inactive'
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """ARM on a fresh, fault-free STATE; stream."""
        session = self.session
        assert session is not None
        try:
            session.arm()
        except DeviceError as err:
            if session.failure is None:
                return self._refused('activate', str(err))
            self.device_error = f'activate: {err}'
            return ERROR
        session.streaming = True
        self.lifecycle = 'active'
        self._say_following()
        self.after_reset = None
        self.get_logger().info('active: the device is armed; streaming samples and commands')
        self._log_events(session)
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """DISARM and wait for the outputs off (ERROR on the error path)."""
        super().on_deactivate(state)
        session = self.session
        assert session is not None
        self.lifecycle = 'inactive'
        session.streaming = False
        self._say_following()
        if self.device_error is not None:
            session.disarm_best_effort()
            return ERROR
        if session.reset is not None:  # the device booted disarmed: no DISARM to wait for
            return SUCCESS if self._reconnect(session) else ERROR
        try:
            session.disarm(wait=True)
        except DeviceError as err:
            self._fail(f'deactivate: {err}')
            return ERROR
        self.get_logger().info('inactive: the device is disarmed, its outputs are off')
        return SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Close the port (ERROR on the error path)."""
        self._close()
        return ERROR if self.device_error is not None else SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """DISARM without waiting; close the port."""
        self._close()
        self.lifecycle = 'finalized'
        return SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """The error path: DISARM without waiting, close the port; unconfigured."""
        self._close()
        self.get_logger().error(f'unconfigured after a device error: {self.device_error}; '
                                f'configure again once the device is back')
        if not self.finished.done():
            self.finished.set_result(False)
        self.publish_status()
        return SUCCESS

    def _close(self) -> None:
        if self._drain_timer is not None:
            self._drain_timer.cancel()
            self.destroy_timer(self._drain_timer)
            self._drain_timer = None
        if self.session is not None:
            self.session.disarm_best_effort()
            self.session.close()
        self.session = None
        self.lifecycle = 'unconfigured'
        self._say_following()

    def _refused(self, transition: str, reason: str) -> TransitionCallbackReturn:
        self.device_error = f'{transition} refused: {reason}'
        self.get_logger().error(self.device_error)
        self.publish_status()
        return FAILURE

    def _fail(self, reason: str) -> None:
        """A device error while configured: say so, then leave through the error path."""
        if self.device_error is not None:
            return
        self.device_error = reason
        self.get_logger().error(f"device error: {reason}; the cart stops on the device's "
                                f'command timeout')
        self.publish_status()
        if self.lifecycle == 'active':
            self.trigger_deactivate()
        elif self.lifecycle == 'inactive':
            self.trigger_cleanup()

    def enter_safe_state(self, reason: str) -> None:
        """A fault of this node's code: the device is disarmed and left."""
        self._fail(reason)

    def destroy_node(self) -> None:
        """Disarm (waiting for the outputs off) and close the port before the node goes."""
        if getattr(self, 'lifecycle', None) == 'active':
            self.trigger_deactivate()
        if getattr(self, 'session', None) is not None:
            self.trigger_cleanup()
        super().destroy_node()

    # Frames and commands --------------------------------------------------------------
    def _schedule(self) -> None:
        executor = self.executor  # called in the serial reader thread
        if executor is not None:
            executor.create_task(self._drain)

    def _drain(self) -> None:
        session = self.session
        if session is None:
            return
        try:
            for sample in session.pump():
                self.counts_pub.publish(self._counts_out.write(
                    EncoderCounts(sample.cart_counts, sample.pendulum_counts), sample.stamp_ns))
        except Exception as err:  # the node's safe state instead of a dead process
            self._callback_failed('frame handling', err)
            return
        self._after(session)

    def _say_following(self) -> None:
        following = self.session is not None and self.session.following
        if following != self._following:
            self._following = following
            self.device_armed_pub.publish(conv.armed_to_msg(following))

    def _after(self, session: RigSession) -> None:
        self._say_following()
        if session.events:
            self._log_events(session)
        if session.failure is not None:
            self._fail(session.failure)
        elif session.reset is not None and self.lifecycle == 'active':
            self.trigger_deactivate()  # on_deactivate runs the handshake
        elif session.reset is not None and self.lifecycle == 'inactive' and \
                self.device_error is None and not self._reconnect(session):
            self.trigger_cleanup()

    def _reconnect(self, session: RigSession) -> bool:
        """Spec 7.1 again after a device reset; False (device_error set) if it failed."""
        ok, text = session.reconnect()
        self.after_reset, self.device_error = (text, None) if ok else (None, text)
        self._log_events(session)
        self.publish_status()
        return ok

    def _log_events(self, session: RigSession) -> None:
        while session.events:
            level, text = session.events.popleft()
            self.log.warning(text[:40], text) if level >= logging.WARNING else \
                self.get_logger().info(text)

    def _on_command(self, data: bytes) -> None:
        session = self.session
        if session is None or not session.streaming:
            return
        try:
            stamp_ns, rate_hz, total = self._stepper_in.read(data)
        except MessageError as err:
            self.log.reject('stepper command', err)
            return
        refusal = session.command(stamp_ns, rate_hz, total)
        if refusal is None:
            self.sample_done(stamp_ns)
        else:
            self.log.warning('command', f'stepper command not sent: {refusal}')
        self._after(session)

    def _on_position(self, data: bytes) -> None:
        session = self.session
        if session is not None and session.streaming:
            with contextlib.suppress(MessageError):  # its consumers reject and count it
                stamp_ns, positions = self._positions_in.read(data)
                session.position_sample(stamp_ns, positions.cart_position_m)
                self._after(session)  # a direction fault, or a report of lost steps

    def health(self) -> NodeStatus:
        """ERROR after a device error and while the device does not follow the loop."""
        return bridge_status(self.session, self.lifecycle, self.device_error, self.after_reset)


def main(args: list[str] | None = None) -> int:
    """Run the bridge unconfigured; ``ros2 lifecycle set`` configures and activates it."""
    return spin_nodes([RigBridge], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
