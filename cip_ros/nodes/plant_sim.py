"""plant_sim: the simulated rig. Publishes encoder counts, consumes stepper pulses.

Two time modes:
- ``lockstep``: publishes /clock and advances one sample only when the stepper
  command for the current sample has come back (deterministic, faster than real
  time; the other nodes run with ``use_sim_time``).
- ``realtime``: steps on a 1 kHz steady-clock timer, applying the newest stepper
  command; a sample whose command has not arrived holds the previous step rate and
  counts as missed.
Ground truth (the true state) goes out on its own topic for analysis.
"""

from __future__ import annotations

from collections.abc import Sequence
import math
from typing import Any

from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.scenarios import get_scenario
from cip_ros.core.sensors import Encoders
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    LOOP_SUBSCRIBER_QOS,
    NodeParameters,
    route_core_logging,
    spec,
    spin_nodes,
    STEADY_CLOCK,
)
from cip_ros.topics import ENCODER_COUNTS, STEPPER_COMMAND, TRUE_STATE

LOCAL = [
    spec('mode', 'lockstep', '', 'lockstep: advance when the command is back; realtime: '
         '1 kHz wall timer', choices=('lockstep', 'realtime')),
    spec('scenario', 'stabilization', '', 'scenario of scenarios.yaml giving the initial '
         'state and the duration'),
    spec('scenario_file', '', '', 'scenarios file ("" = the packaged config/scenarios.yaml)'),
    spec('duration_s', 0.0, 's', 'samples to run; 0 = the scenario duration, < 0 = forever',
         low=-1.0),
    spec('wait_for_subscribers', 1, '', 'subscribers of encoder/counts to wait for before '
         'the first sample (the encoder driver, plus a recorder)', low=1),
    spec('resend_timeout_s', 0.25, 's', 'lockstep: resend a sample whose command has not '
         'come back after this long', low=0.001),
]


class PlantSim(Node):
    """The plant simulation node (stands in for the rig's encoders and stepper)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('plant_sim', namespace=kwargs.pop('namespace', '/cip'), **kwargs)
        route_core_logging(self)
        self.params = NodeParameters(self, ('top', 'plant', 'stepper', 'encoder'), LOCAL,
                                     check=self._check)
        config, values = self.params.config, self.params.values
        self.mode: str = values['mode']
        scenario = get_scenario(values['scenario'], values['scenario_file'] or None)
        duration = values['duration_s'] or scenario.duration_s
        self.dt_ns = int(round(1e9 / config.sample_rate_hz))
        self.samples = (-1 if duration < 0 else
                        int(round(duration * config.sample_rate_hz)) + 1)
        self.plant = CartPendulumPlant(config.plant, config.stepper, config.dt_s,
                                       scenario.initial_state)
        self.encoders = Encoders(config.encoder)
        self.finished: Future[bool] = Future()
        self.applied_samples = 0
        self.missed_samples = 0
        self.rejected_messages = 0
        self.latencies_ns: list[int] = []
        self._last_command: tuple[int, float, int] | None = None  # stamp, rate, total
        self._rate_hz = 0.0
        self._stamp_ns = 0
        self._sent_at_ns = 0
        self._started = False
        self._truth_msg: JointState | None = None
        self._counts_msg: JointState | None = None

        self.counts_pub = self.create_publisher(JointState, ENCODER_COUNTS.name,
                                                LOOP_PUBLISHER_QOS)
        self.truth_pub = self.create_publisher(JointState, TRUE_STATE.name,
                                               LOOP_PUBLISHER_QOS)
        self.clock_pub = self.create_publisher(Clock, '/clock', 10)
        self.create_subscription(JointState, STEPPER_COMMAND.name, self._on_command,
                                 LOOP_SUBSCRIBER_QOS)
        if self.mode == 'lockstep':
            self._timer = self.create_timer(0.01, self._lockstep_watch, clock=STEADY_CLOCK)
        else:
            self._timer = self.create_timer(config.dt_s, self._realtime_tick,
                                            clock=STEADY_CLOCK)
        self.get_logger().info(
            f'{self.mode} plant, scenario {scenario.name}, '
            f'{"unbounded" if self.samples < 0 else self.samples} samples at '
            f'{config.sample_rate_hz:g} Hz')

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        get_scenario(values['scenario'], values['scenario_file'] or None)

    # Both modes -------------------------------------------------------------------
    def _ready(self) -> bool:
        return (self.counts_pub.get_subscription_count() >= self.params.values[
            'wait_for_subscribers'] and self.count_publishers(self.resolve_topic_name(
                STEPPER_COMMAND.name)) >= 1)

    def _publish_sample(self) -> None:
        stamp = conv.ns_to_stamp(self._stamp_ns)
        state = self.plant.state
        if self.mode == 'lockstep':
            self.clock_pub.publish(Clock(clock=stamp))
        self._truth_msg = conv.state_to_msg(state, stamp, self._truth_msg)
        self._counts_msg = conv.counts_to_msg(self.encoders.read(state), stamp,
                                              self._counts_msg)
        self.truth_pub.publish(self._truth_msg)
        self.counts_pub.publish(self._counts_msg)
        self._sent_at_ns = STEADY_CLOCK.now().nanoseconds

    def _done(self) -> bool:
        if self.samples >= 0 and self.plant.sample >= self.samples - 1:
            self._timer.cancel()
            if not self.finished.done():
                self.get_logger().info(
                    f'finished {self.plant.sample + 1} samples: {self.applied_samples} '
                    f'commands applied, {self.missed_samples} missed')
                self.finished.set_result(True)
            return True
        return False

    def _on_command(self, msg: JointState) -> None:
        try:
            rate, total = conv.msg_to_stepper(msg)
        except MessageError as err:
            self.rejected_messages += 1
            self.get_logger().warning(f'rejected stepper command: {err}',
                                      throttle_duration_sec=1.0)
            return
        stamp = conv.stamp_to_ns(msg.header.stamp)
        if self.mode == 'realtime':
            if stamp == self._stamp_ns:
                self.latencies_ns.append(self.get_clock().now().nanoseconds - stamp)
            self._last_command = (stamp, rate, total)
            return
        if not self._started or stamp != self._stamp_ns or self.finished.done():
            return  # a stale or repeated reply
        if self._done():
            return
        self.plant.advance(rate, total)
        self.applied_samples += 1
        self._stamp_ns = self.plant.sample * self.dt_ns
        self._publish_sample()

    # Lock-step --------------------------------------------------------------------
    def _lockstep_watch(self) -> None:
        if not self._started:
            if self._ready():
                self._started = True
                self._publish_sample()
            return
        waited = (STEADY_CLOCK.now().nanoseconds - self._sent_at_ns) * 1e-9
        if waited > self.params.values['resend_timeout_s'] and not self.finished.done():
            self.get_logger().warning(
                f'no command for sample {self.plant.sample} after {waited:.3f} s: resending',
                throttle_duration_sec=1.0)
            self._publish_sample()

    # Real time ---------------------------------------------------------------------
    def _realtime_tick(self) -> None:
        if not self._started:
            if not self._ready():
                return
            self._started = True
        else:
            if self._done():
                return
            command = self._last_command
            if command is not None and command[0] == self._stamp_ns:
                _, self._rate_hz, total = command
                self.applied_samples += 1
            else:
                # Late or lost: the pulse generator keeps its previous rate.
                total = self.plant.total_microsteps + int(round(self._rate_hz
                                                                * self.plant.dt_s))
                self.missed_samples += 1
            self.plant.advance(self._rate_hz, total)
        self._stamp_ns = self.get_clock().now().nanoseconds
        self._publish_sample()

    def cycle_statistics(self) -> dict[str, float]:
        """Applied and missed samples so far (real time: commands in time)."""
        total = self.applied_samples + self.missed_samples
        return {'applied': self.applied_samples, 'missed': self.missed_samples,
                'applied_fraction': self.applied_samples / total if total else math.nan}


def main(args: list[str] | None = None) -> int:
    """Run plant_sim until its scenario ends (or forever with duration_s < 0)."""
    return spin_nodes([PlantSim], args, until=_finished)


def _finished(nodes: Sequence[Node]) -> Future[bool]:
    plant = nodes[0]
    assert isinstance(plant, PlantSim)
    return plant.finished


if __name__ == '__main__':
    raise SystemExit(main())


