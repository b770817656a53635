"""recorder: every loop topic, the ground truth and /clock into a rosbag2 bag.

Raw subscriptions hand the CDR bytes straight to the BagWriter (MCAP or sqlite3), so
recording costs no deserialisation. Each message is logged with the time of the data's
clock: simulated time in lock-step (the newest /clock the recorder has recorded, so
``ros2 bag play --clock`` replays the run in its own time), the wall clock in real time.
The bag is closed in ``destroy_node`` (complete on SIGINT/SIGTERM); chunks or
transactions are closed every ``recorder.flush_period_s``, bounding the loss after a
SIGKILL (``repair`` makes the rest readable).

The recorder subscribes to ``encoder/counts`` last, ``recorder.settle_s`` after its other
subscriptions have matched their publishers: a plant waiting for two subscribers of its
counts (the encoder driver and the recorder) starts only when every recorded topic is
connected, and the publishers, which see a match some ms after the recorder does, have
seen it too. Nothing is missed at the start, and the loop publishers stay volatile, so a
tool that joins late gets live data only.

In lock-step the recorder reports on ``recorder/progress`` the stamp of the newest encoder
sample it has recorded, every PROGRESS_EVERY samples; the plant keeps within
``cip_ros.sim.pacing.RECORDER_LEAD_NS`` of it, so a recorder in a process of its own,
slower than the loop, slows the run instead of losing messages.

A bag that can no longer be written (a full disk, an I/O error) ends the recording, not
the loop: the recorder stops writing, reports ERROR on /diagnostics and closes what it
has; with ``safety.stop_on_record_loss`` the controller then stops the cart.
"""

from __future__ import annotations

from collections.abc import Callable
import json
from pathlib import Path
import time
from typing import Any

from rclpy.subscription import Subscription
from std_msgs.msg import Int64

from cip_ros.bags import BagFailure, BagWriter, qos_profile_yaml
from cip_ros.bags.errors import BagError
from cip_ros.bags.metadata import parse_run_description
from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.graph.interfaces import INTERFACES, publishers_of, QOS
from cip_ros.graph.topics import (
    CLOCK_TOPIC,
    DIAGNOSTICS,
    ENCODER_COUNTS,
    LOOP_TOPICS,
    RECORDER_PROGRESS,
    SURFACE,
    Topic,
    TRUE_STATE,
)
from cip_ros.ros.base import CipNode
from cip_ros.ros.command_line import PARAMETER_FILES
from cip_ros.ros.conversions import stamp_of_cdr
from cip_ros.ros.diagnostics import NodeStatus
from cip_ros.ros.logs import callback_done, callback_of
from cip_ros.ros.run_description import package_version, RunDescriber
from cip_ros.ros.spin import spin_nodes

GATE_PERIOD_S = 0.005
NOT_RECORDING = 1 << 62
"""The progress a recorder that stopped recording reports: beyond every sample."""
PROGRESS_EVERY = 100
"""Lock-step: the recorder reports its progress every this many encoder samples."""
FLUSH_TIMER_S = 0.1


class Recorder(CipNode):
    """Records the graph's topics while it runs."""

    NAME = 'recorder'
    TASK = 'bag'
    USES_SIM_TIME_IN_LOCKSTEP = False  # its log time is the /clock it records
    RUNTIME_CHANGES = False  # read once at start: the bag is open by then

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.params = self.declare_config(self._prepare)
        config = self.params.config.recorder
        self.sim_time = not self.realtime
        self.failed: str | None = None
        self.dropped_messages = 0
        path = Path(config.bag_path or time.strftime('bags/cip_%Y%m%d_%H%M%S'))
        self.bag = BagWriter(path, storage=config.storage, flush_period_s=config.flush_period_s,
                             compression=config.compression, on_failure=self._on_bag_failure)
        self.bag.open()
        # The sample rate lets the analysis count dropped samples without keeping every gap.
        metadata = {'sample_rate_hz': self.params.config.sample_rate_hz,
                    **self.params.prepared, 'time_base': 'sim' if self.sim_time else 'wall',
                    'package_version': package_version(),
                    'parameter_files': json.dumps(PARAMETER_FILES) if PARAMETER_FILES else None}
        self.bag.set_metadata(metadata)
        self._describer = RunDescriber(self, self._described)
        self._sim_now_ns = 0
        self._progress_pub = self.publisher(RECORDER_PROGRESS) if self.sim_time else None
        self._counts_recorded = 0
        self._newest: dict[str, int] = {}
        """Lock-step: the newest stamp recorded per loop topic."""
        self._reported = -2
        """Lock-step: the newest /clock it recorded, the log time of what comes next."""
        self._log_time: Callable[[], int] = (
            (lambda: self._sim_now_ns) if self.sim_time else time.time_ns)
        topics = self._register_topics(config.record_diagnostics)
        self._loop_topics = {self.resolve_topic_name(t.name) for t in (*LOOP_TOPICS, SURFACE)}
        self._counts_topic = self.resolve_topic_name(ENCODER_COUNTS.name)
        self._subs: dict[str, Subscription[Any]] = {}
        self._pending = [t for t in topics if t is ENCODER_COUNTS]
        for topic in topics:
            if topic is not ENCODER_COUNTS:
                self._subscribe(topic)
        self._waited_since = time.monotonic_ns()
        self._matched_at: int | None = None
        self._gate_timer = self.every(GATE_PERIOD_S, self._open_gate)
        self.every(FLUSH_TIMER_S, self._flush, held=True)
        self.start_diagnostics(self.params.config.diagnostics_period_s)
        self.get_logger().info(f'recording {len(topics)} topics into {path} ({config.storage}, '
                               f'{"simulated" if self.sim_time else "wall-clock"} log time)')
        if config.storage == 'sqlite3' and self.realtime:
            self.get_logger().warning(
                'recorder.storage = sqlite3 in real time: SQLite commits in a thread of its '
                'own, yet a composed loop misses more samples with it than with mcap '
                '(benchmarks/bench_recording.py); recorder.storage:=mcap is recommended')

    def _described(self, values: dict[str, Any]) -> None:
        """What a node said about the run (RunDescriber) goes into the bag."""
        try:
            self.bag.set_metadata(values)
        except BagError as err:  # closed, or run.yaml cannot be written
            self.log.error('run description', f'run description not written: {err}')

    @staticmethod
    def _prepare(config: Config) -> dict[str, Any]:
        return parse_run_description(config.recorder.metadata_json)

    def _register_topics(self, diagnostics: bool) -> list[Topic]:
        """The topics to record, each added to the bag with its publisher's QoS."""
        topics = [t for t in (*LOOP_TOPICS, SURFACE)
                  if t is not TRUE_STATE or self.params.config.recorder.record_ground_truth]
        topics += [CLOCK_TOPIC] if self.sim_time else []
        topics += [DIAGNOSTICS] if diagnostics else []
        for topic in topics:
            offered = QOS[next(INTERFACES[n].publication(topic).qos  # type: ignore[union-attr]
                               for n in publishers_of(topic))]
            self.bag.add_topic(self.resolve_topic_name(topic.name), topic.msgtype,
                               qos_profile_yaml(reliability=offered.reliability,
                                                durability=offered.durability,
                                                depth=offered.depth))
        return topics

    def _subscribe(self, topic: Topic) -> None:
        name = self.resolve_topic_name(topic.name)
        self._subs[name] = self.subscribe(topic, self._writer(name), raw=True)

    def _writer(self, name: str) -> Callable[[bytes], None]:
        bag, log_time = self.bag, self._log_time
        if name == '/clock':
            return self._write_clock
        if self.sim_time and name in self._loop_topics:
            return lambda data: self._write_sample(name, data)

        def write(data: bytes) -> None:
            if self.failed is not None:
                self.dropped_messages += 1
                return
            bag.write(name, log_time(), data)  # a storage failure calls _on_bag_failure
        return write

    def _write_sample(self, name: str, data: bytes) -> None:
        # Lock-step: simulated time stands still until the sample's command is back, so
        # every message of a sample is received at its stamp (the newest /clock may lag).
        if self.failed is not None:
            self.dropped_messages += 1
            return
        try:
            stamp_ns = stamp_of_cdr(data)
        except MessageError:
            stamp_ns = -1  # its consumers reject it; the bag keeps it
        self.bag.write(name, max(self._sim_now_ns, stamp_ns), data)
        self._newest[name] = stamp_ns
        if name == self._counts_topic:
            self._counts_recorded += 1
            if self._counts_recorded % PROGRESS_EVERY == 0:
                self._report_progress()

    def _report_progress(self) -> None:
        # Lock-step: the plant stays within RECORDER_LEAD_NS of this (sim.pacing) and
        # ends the run once it is the last sample. A sample is in the bag once every loop
        # topic that has had a message has one of it.
        if self.failed is not None:
            return  # NOT_RECORDING went out: a lower value would replace it (keep last 1)
        progress = min(self._newest.values()) if self._newest else -1
        if self._progress_pub is not None and progress != self._reported:
            self._reported = progress
            self._progress_pub.publish(Int64(data=progress))

    def _write_clock(self, data: bytes) -> None:
        # The simulated time, read from the message it records: the same time a
        # use_sim_time clock would give, without a second /clock subscription.
        try:
            self._sim_now_ns = max(self._sim_now_ns, stamp_of_cdr(data))
        except MessageError as err:
            self.log.reject('clock', err)
        if self.failed is not None:
            self.dropped_messages += 1
            return
        self.bag.write('/clock', self._sim_now_ns, data)

    def _flush(self) -> None:
        if self.failed is None:
            self.bag.flush()
            self._report_progress()  # also when fewer than PROGRESS_EVERY samples came

    def _on_bag_failure(self, failure: BagFailure) -> None:
        self._lost(f'{failure.reason} (while {failure.during}; {failure.lost_messages} '
                   f'messages of the last flush lost)')

    def _lost(self, reason: str) -> None:
        """The bag cannot be written: stop recording; the loop runs on.

        The subscriptions stay (their messages are counted and dropped): this may run
        inside one of their callbacks.
        """
        self.failed = reason
        kept = ('nothing of the bag is left' if self.bag.removed
                else 'the bag keeps what was written before')
        self.get_logger().error(f'recording stopped: {reason}; {kept} (the loop runs on)')
        if self._progress_pub is not None:  # a lock-step plant must not wait for it now
            self._progress_pub.publish(Int64(data=NOT_RECORDING))
        if self.diagnostics is not None:
            self.diagnostics.publish()

    def enter_safe_state(self, reason: str) -> None:
        """A fault: stop recording."""
        if self.failed is None:
            self._lost(reason)

    def _open_gate(self) -> None:
        config, now = self.params.config.recorder, time.monotonic_ns()
        unmatched = [n for n, s in self._subs.items() if s.get_publisher_count() == 0
                     and n not in ('/diagnostics', '/clock')]
        waited = (now - self._waited_since) * 1e-9
        if unmatched and waited < config.match_timeout_s:
            return
        if not unmatched:
            self._matched_at = self._matched_at or now
            if (now - self._matched_at) * 1e-9 < config.settle_s:
                return
        else:
            self.get_logger().warning(f'no publisher yet on {", ".join(unmatched)}; recording '
                                      f'anyway')
        self._gate_timer.cancel()
        if self.failed is None:
            for topic in self._pending:
                self._subscribe(topic)
        self._pending = []
        self._report_progress()  # nothing recorded yet (-1): the plant may start

    def run_time_ns(self) -> int:
        """Lock-step: the newest /clock recorded; real time: the wall clock."""
        return self._sim_now_ns if self.sim_time else time.time_ns()

    def health(self) -> NodeStatus:
        """OK while recording; ERROR once the bag cannot be written."""
        counts = self.bag.message_counts
        values = [('bag', str(self.bag.path)), ('messages', sum(counts.values())),
                  ('dropped_messages', self.dropped_messages)]
        if self.failed is not None:
            return Health.ERROR, f'recording stopped: {self.failed}', values
        return Health.OK, 'recording', values

    def destroy_node(self) -> None:
        """Close the bag (metadata.yaml written) before the node goes."""
        if not hasattr(self, 'bag'):  # the bag could not be opened: nothing to close
            super().destroy_node()
            return
        previous = callback_of(self)  # the bag's own log lines are the recorder's
        try:
            self.bag.close()
            self.get_logger().info(f'bag {self.bag.path} closed: {self.bag.message_counts}')
        except BagError as err:
            self.get_logger().error(f'bag {self.bag.path} could not be closed: {err}; '
                                    f'`repair {self.bag.path}` recovers what was written')
        finally:
            callback_done(previous)
            super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM; the bag is complete on either."""
    return spin_nodes([Recorder], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
