"""state_estimator: joint positions plus the applied acceleration to the full state.

The estimator fuses sample k's positions with the acceleration the stepper applied at
sample k-1. With ``estimator.input_sync: wait`` (the default in lock-step) it holds
sample k until that acceleration has arrived, so a lock-step run is deterministic; with
``latest`` (real time) it uses the newest acceleration it has.

Inputs with non-finite values, wrong joint names or lengths, stamps older than the last
sample, stamps ahead of the newest known time (the wall clock in real time, /clock in
lock-step, and for the applied acceleration the newest position sample), or (real
time) stamps older than ``safety.max_input_age_s`` are rejected and counted; no
estimate goes out for them, so the controller, starved, stops commanding. The status
turns WARN when no positions have come for ``safety.max_input_age_s``, STALE after a
whole diagnostics period.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.estimation import DifferenceEstimator, KalmanEstimator, make_estimator
from cip_ros.core.health import Health
from cip_ros.core.records import JointPositions
from cip_ros.core.safety import check_not_future, check_stamp_order
from cip_ros.graph.topics import APPLIED_ACCELERATION, JOINT_POSITIONS, STATE_ESTIMATE
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.diagnostics import input_health, NodeStatus
from cip_ros.ros.replies import SampleReplies
from cip_ros.ros.spin import spin_nodes

Estimator = KalmanEstimator | DifferenceEstimator


class Setup(NamedTuple):
    """What a configuration of the estimator needs, built before it is accepted."""

    estimator: Estimator
    design_key: tuple[Any, ...]
    waits_for_input: bool


class StateEstimator(CipNode):
    """Runs the core estimator once per position sample."""

    NAME = 'state_estimator'
    CHAIN_PLACE = 2
    TASK = 'estimate'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.estimator: Estimator | None = None
        self.params = self.declare_config(self._prepare, self._apply)
        self.dropped_samples = 0
        self.replies = SampleReplies(self._send, self.sample_done)
        self._positions_in = conv.PositionsIn()
        self._applied_in = conv.AccelIn('applied acceleration')
        self._state_out = conv.StateOut()
        self._applied = (-1, 0.0)  # stamp of the sample it was applied at, value
        self._pending: tuple[int, JointPositions] | None = None
        self._apply(self.params.config, self.params.prepared)
        self.pub = self.publisher(STATE_ESTIMATE)
        self.subscribe(JOINT_POSITIONS, self._on_positions, raw=True)
        self.subscribe(APPLIED_ACCELERATION, self._on_applied, raw=True)
        self.start_diagnostics(self.params.config.diagnostics_period_s)

    # Parameters ----------------------------------------------------------------------
    def _prepare(self, config: Config) -> Setup:
        key = (config.model, config.estimator.estimator_type,
               config.estimator.cart_accel_noise_m_s2,
               config.estimator.pendulum_accel_noise_rad_s2,
               config.estimator.difference_cutoff_hz, config.encoder.cart_counts_per_m,
               config.encoder.pendulum_counts_per_rev, config.dt_s)
        current = self.estimator
        if current is not None and key == self.params.prepared.design_key:
            estimator: Estimator = current  # only node settings changed: the estimate runs on
        else:
            estimator = make_estimator(config.model, config.estimator, config.encoder,
                                       config.dt_s)
        sync = config.estimator.input_sync
        waits = (config.mode == 'lockstep') if sync == 'auto' else sync == 'wait'
        return Setup(estimator, key, waits)

    def _apply(self, config: Config, setup: Setup) -> None:
        if self.estimator is not None and setup.estimator is not self.estimator:
            self.get_logger().info('estimator redesigned; it re-initialises on the next sample')
        self.estimator = setup.estimator
        self.waits_for_input = setup.waits_for_input
        self.set_input_limits(config)

    # Per sample ----------------------------------------------------------------------
    def _on_applied(self, data: bytes) -> None:
        try:
            stamp_ns, value = self._applied_in.read(data)
            check_stamp_order(stamp_ns, self._applied[0])
            # The applied acceleration answers a position sample this node has seen.
            check_not_future(stamp_ns, self.replies.answered_ns, self._max_future_ns)
        except MessageError as err:
            self.log.reject('applied acceleration', err)
            return
        self._applied = (stamp_ns, value)
        pending = self._pending
        if pending is not None and stamp_ns == self.replies.answered_ns:
            self._pending = None
            self._estimate(*pending)

    def _on_positions(self, data: bytes) -> None:
        if self.fault is not None:
            return
        try:
            stamp_ns, positions = self._positions_in.read(data)
            self.replies.check(stamp_ns)
            self.check_input_time(stamp_ns)
        except MessageError as err:
            self.log.reject('joint positions', err)
            return
        answered = self.replies.answered_ns
        if self.replies.repeat(stamp_ns):
            return
        if answered >= 0 and self.waits_for_input and self._applied[0] != answered:
            if self._pending is not None:
                self.dropped_samples += 1  # superseded before its input came
            self._pending = (stamp_ns, positions)
            return
        self._estimate(stamp_ns, positions)

    def _estimate(self, stamp_ns: int, positions: JointPositions) -> None:
        first = self.replies.answered_ns < 0
        assert self.estimator is not None
        state = self.estimator.update(positions, 0.0 if first else self._applied[1])
        self.replies.answer(stamp_ns, self._state_out.write(state, stamp_ns))

    def _send(self, messages: tuple[bytes, ...]) -> None:
        self.pub.publish(messages[0])

    def enter_safe_state(self, reason: str) -> None:
        """A fault: publish no estimate (the controller starves and trips)."""
        self._pending = None

    # Diagnostics ---------------------------------------------------------------------
    def health(self) -> NodeStatus:
        """OK while estimating; WARN or STALE when positions stop."""
        config = self.params.config
        stopped = input_health(self.monitor, config.safety.max_input_age_s,
                               config.diagnostics_period_s, 'position sample')
        if self.replies.answered_ns < 0:
            level, message = Health.OK, 'waiting for the first sample'
        elif stopped is not None:
            level, message = stopped[0], stopped[1]
        elif self._pending is not None:
            level, message = Health.OK, 'waiting for the applied acceleration'
        else:
            level, message = Health.OK, 'estimating'
        return level, message, [('estimator_type', config.estimator.estimator_type),
                                ('waits_for_input', self.waits_for_input),
                                ('dropped_samples', self.dropped_samples)]


def main(args: list[str] | None = None) -> int:
    """Run the state estimator."""
    return spin_nodes([StateEstimator], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
