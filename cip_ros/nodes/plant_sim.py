"""plant_sim: the simulated rig. Publishes encoder counts, consumes stepper pulses.

It adapts ``cip_ros.sim.rig.SimulatedRig`` (plant, encoders, pulse generator) to topics
and timers; the time modes' rules are in ``cip_ros.sim.pacing`` and the cycle accounting
in ``cip_ros.sim.cycles`` (docs/time.md):

- ``lockstep``: publishes /clock (every ``CLOCK_PERIOD_NS`` of simulated time) and
  advances one sample only when the stepper command for the current sample has come
  back (deterministic, faster than real time); a sample is resent after
  ``sim.resend_timeout_s``, and once the loop has run, no command for
  ``safety.stall_timeout_s`` ends the run with an error (exit code 2). With a recorder
  that reports its progress (``recorder/progress``) it stays within
  ``RECORDER_LEAD_NS`` of it, so a recorder in a process of its own loses nothing.
- ``realtime``: steps on a 1 kHz steady-clock timer at the newest stepper command, like
  the rig's pulse generator, whose command timeout (``safety.pulse_timeout_s``) ramps the
  cart to a stop when the commands stop and disarms it (``device/armed`` false, until a
  command from rest). Until a stepper command answers one of its samples the pendulum
  is held at the initial state (``sim.hold_until_reply``).

Ground truth goes out on its own topic for analysis. ``push`` (std_msgs/Float64, at most
``PUSH_RATE_HZ`` a second) adds a change of theta_dot, a push on the pendulum.
"""

from __future__ import annotations

from collections.abc import Sequence
import time
from typing import Any

from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Int64

from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.scenarios import get_scenario, Scenario
from cip_ros.graph.topics import (
    CLOCK_TOPIC,
    DEVICE_ARMED,
    ENCODER_COUNTS,
    PUSH,
    RECORDER_PROGRESS,
    STEPPER_COMMAND,
    TRUE_STATE,
)
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.diagnostics import NodeStatus
from cip_ros.ros.logs import RateLimit
from cip_ros.ros.spin import spin_nodes
from cip_ros.sim.session import SimSession

PUSH_RATE_HZ = 50.0
"""Pushes taken per second at most; more are counted and dropped unread."""
LOCKSTEP_WATCH_PERIOD_S = 0.01


class PlantSim(CipNode):
    """The plant simulation node (stands in for the rig's encoders and stepper)."""

    NAME = 'plant_sim'
    CHAIN_PLACE = 5
    TASK = 'simulated rig'
    HARDWARE_ID = 'simulation'
    USES_SIM_TIME_IN_LOCKSTEP = False  # it publishes /clock
    RUNTIME_CHANGES = False  # the simulated rig is built once, as a rig is

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.params = self.declare_config(self._prepare)
        config, (scenario, self.session) = self.params.config, self.params.prepared
        self.rig, self.cycles, self.gate = self.session.rig, self.session.cycles, \
            self.session.gate
        self.lockstep = self.session.lockstep
        self.pushes = RateLimit(PUSH_RATE_HZ, burst=5)
        self.finished: Future[bool] = Future()
        self._counts_out = conv.CountsOut()
        self._truth_out = conv.StateOut()
        self._clock_out = conv.ClockOut()
        self.recorder = self.session.recorder
        self._command_in = conv.StepperIn()
        self.counts_pub = self.publisher(ENCODER_COUNTS)
        self.truth_pub = self.publisher(TRUE_STATE)
        self.device_armed_pub = self.publisher(DEVICE_ARMED)
        self.device_armed_pub.publish(conv.armed_to_msg(True))
        self.subscribe(STEPPER_COMMAND, self._on_command, raw=True)
        self.subscribe(PUSH, self._on_push, raw=True)
        if self.lockstep:
            self.clock_pub = self.publisher(CLOCK_TOPIC)
            self.subscribe(RECORDER_PROGRESS, self._on_recorder_progress)
        self.start_diagnostics(config.diagnostics_period_s)
        if self.lockstep:
            self._timer = self.every(LOCKSTEP_WATCH_PERIOD_S, self._lockstep_watch)
        else:
            self._timer = self.every(config.dt_s, self._realtime_tick, resettable=True)
        samples = self.session.samples
        self.get_logger().info(f'{config.mode} plant, scenario {scenario.name}, '
                               f'{"unbounded" if samples < 0 else samples} samples at '
                               f'{config.sample_rate_hz:g} Hz')

    @staticmethod
    def _prepare(config: Config) -> tuple[Scenario, SimSession]:
        scenario = get_scenario(config.scenario, config.scenario_file or None)
        return scenario, SimSession(config, scenario)

    # Publishing ---------------------------------------------------------------------
    def _ready(self) -> bool:
        wanted = self.params.config.sim.wait_for_subscribers
        return self.counts_pub.get_subscription_count() >= wanted and self.count_publishers(
            self.resolve_topic_name(STEPPER_COMMAND.name)) >= 1

    def _publish_sample(self, resend: bool = False) -> None:
        stamp_ns = self.session.stamp_ns
        if self.lockstep:
            if not resend and self.recorder.hold(stamp_ns):
                return  # sent when the recorder has caught up
            pacer = self.session.pacer
            if pacer.clock_due(stamp_ns, resend):
                self.clock_pub.publish(self._clock_out.write(stamp_ns))
            pacer.sent(time.monotonic_ns(), resend)
        self._publish_counts(stamp_ns)  # the loop's input first, then the analysis topic
        self.truth_pub.publish(self._truth_out.write(self.rig.state, stamp_ns))
        if self.rig.at_end_stop:
            self.log.error('end stop', lambda: (
                f'cart at the end stop: x = {self.rig.state[0]:.4f} m, |x| >= '
                f'safety.end_stop_m = {self.params.config.safety.end_stop_m:g} m'))

    def _publish_counts(self, stamp_ns: int) -> None:
        self.counts_pub.publish(self._counts_out.write(self.rig.counts(), stamp_ns))

    def _finish(self, ok: bool, message: str) -> None:
        self._timer.cancel()
        if not self.finished.done():
            (self.get_logger().info if ok else self.get_logger().error)(message)
            if self.diagnostics is not None:
                self.diagnostics.publish()
            self.finished.set_result(ok)

    def _end_if_done(self) -> bool:
        if not self.session.done():
            return False
        if self.rig.fault is not None:
            self._finish(False, f'simulation fault: {self.rig.fault}; the run ends')
        elif not (self.lockstep and self.recorder.behind_at_end(time.monotonic_ns())):
            if self.recorder.timed_out:
                self.get_logger().warning('the recorder has not reported the last sample; '
                                          'ending the run')
            self._finish(True, self.summary())
        return True

    def enter_safe_state(self, reason: str) -> None:
        """A fault of the simulation: stop it and end the run with an error."""
        self._finish(False, f'the simulation stops: {reason}')

    def input_contested(self, reason: str) -> None:
        """A second commander: in lock-step the run ends.

        In real time, as on a rig's device, its commands stop counting and the pulse
        generator's timeout ramps the cart to a stop.
        """
        if self.lockstep:
            super().input_contested(reason)
        else:
            self.get_logger().error(f'{reason}; the pulse generator stops the cart')

    # Inputs -------------------------------------------------------------------------
    def _on_push(self, data: bytes) -> None:
        if not self.pushes.allow():
            return
        try:
            change = conv.push_from_cdr(data)
            self.rig.push(change)
        except MessageError as err:
            self.log.reject('push', err)
            return
        self.log.info('push', f'pendulum pushed: theta_dot += {change:g} rad/s')

    def _on_command(self, data: bytes) -> None:
        try:
            stamp, rate, total = self._command_in.read(data)
        except MessageError as err:
            self.log.reject('stepper command', err)
            return
        if not self.lockstep:
            if self.session.realtime_command(stamp, rate, total, time.time_ns()):
                self.sample_done(stamp)
            return
        if self.finished.done() or self._end_if_done():
            return
        try:
            advanced = self.session.lockstep_command(stamp, rate, total)
        except MessageError as err:
            self.log.reject('stepper command', err)
            return
        if advanced:
            self.sample_done(stamp)
            self._publish_sample()

    def _on_recorder_progress(self, msg: Int64) -> None:
        self.recorder.report(int(msg.data))
        if self.finished.done():
            return
        if self.recorder.held:
            self._publish_sample()
        elif self.session.started:
            self._end_if_done()

    # Timers -------------------------------------------------------------------------
    def _lockstep_watch(self) -> None:
        session = self.session
        topic = self.resolve_topic_name(RECORDER_PROGRESS.name)
        self.recorder.present = self.count_publishers(topic) > 0
        if self.recorder.held:
            if not self.recorder.must_hold(session.stamp_ns):  # the recorder went
                self._publish_sample()
            elif self.recorder.stalled(time.monotonic_ns()):
                self.get_logger().error(f'{self.recorder.abandoned}: the run goes on without '
                                        f'waiting for it; its bag may miss samples from here')
                self._publish_sample()
            return
        if session.started and not self.finished.done() and self._end_if_done():
            return  # waiting for the recorder to report the last sample
        if not session.started:
            if self._ready():
                session.lockstep_start()
                self._publish_sample()
            return
        if self.finished.done():
            return
        now = time.monotonic_ns()
        due = session.lockstep_due(now)
        if due == 'stall':
            self._finish(False, f'loop stalled at sample {self.rig.plant.sample}: no stepper '
                                f'command for {session.pacer.waited_s(now):.3f} s > '
                                f'safety.stall_timeout_s (a tripped or disarmed controller, or '
                                f'a node down); ending the run')
        elif due == 'resend':
            self.log.warning('resend', lambda: (
                f'no command for sample {self.rig.plant.sample} after '
                f'{session.pacer.waited_s(now):.3f} s: resending'))
            self._publish_sample(resend=True)

    def _realtime_tick(self) -> None:
        if not self.session.started and not self._ready():
            return
        tick = self.session.realtime_tick(self.get_clock().now().nanoseconds)
        if tick.kind == 'held':
            self._publish_counts(tick.stamp_ns)
        elif tick.kind == 'done':
            self._end_if_done()
        elif tick.kind == 'sample':
            if tick.rejected is not None:
                self.log.reject('stepper command', tick.rejected)
            for event in tick.events:
                self._pulse_event(event)
            if tick.restart_timer:
                self._timer.reset()
            self._publish_sample()

    def _pulse_event(self, event: str) -> None:
        self.get_logger().warning(self.session.pulse_event_text(event))
        if event != 'stopped':  # the generator disarmed (ramp) or armed again
            self.device_armed_pub.publish(conv.armed_to_msg(event == 'rearmed'))
        self.publish_status()

    def run_time_ns(self) -> int:
        """Lock-step: the current sample's simulated time; real time: the wall clock."""
        return self.session.stamp_ns if self.lockstep else time.time_ns()

    def cycle_statistics(self) -> dict[str, Any]:
        """Cycles so far: applied (in time + late) and missed, fractions, latency (ms)."""
        return self.cycles.statistics()

    def summary(self) -> str:
        """The closing log line: samples, cycles applied / missed, end-to-end latency."""
        return self.cycles.summary(self.rig.plant.sample + 1, not self.lockstep, self.gate.held)

    # Diagnostics ----------------------------------------------------------------------
    def health(self) -> NodeStatus:
        """Running, holding or finished; WARN on missed cycles, ERROR on a stall or end stop."""
        level, message, values = self.session.health(self.finished.done(), self.pushes.dropped)
        if level is Health.WARN:
            self.get_logger().warning(f'{message} (no stepper command in time)')
        return level, message, values

def main(args: list[str] | None = None) -> int:
    """Run plant_sim until its scenario ends (or forever with sim.duration_s < 0)."""
    return spin_nodes([PlantSim], args, until=_finished, fresh_process=True)


def _finished(nodes: Sequence[Node]) -> Future[bool]:
    plant = nodes[0]
    assert isinstance(plant, PlantSim)
    return plant.finished


if __name__ == '__main__':
    raise SystemExit(main())
