"""The floor of the five-process real-time loop: the same ring with do-nothing nodes.

    .venv/bin/python benchmarks/bench_ring_floor.py [--runs 3] [--seconds 10]
        [--layout processes|composed] [--lockstep]

A source node publishes a stamped sensor_msgs/JointState on a 1 kHz wall timer; four
relay nodes pass it on, each as soon as it arrives (one topic per hop, the loop's QoS
and Fast DDS transport, each node on its own EventsExecutor); the source takes the
fifth hop's message back. That is the five-hop ring of the cip_ros loop (plant ->
encoder driver -> estimator -> controller -> stepper driver -> plant) with the nodes'
work taken out, so no node code can do better than it does.

Figures, with the same meaning as in bench_graph.py: ``applied`` = fraction of timer
ticks that found a reply newer than the previous tick's; latency = source stamp ->
reply back at the source; CPU cores summed over the processes. ``--layout composed``
runs the five nodes in one process on one executor, for comparison. ``--lockstep``
runs the composed ring as fast as it goes instead: the source sends the next message as
soon as the reply to the last one is back, and the figure is steps per second (the
floor of the lock-step graph, which waits for each sample's command the same way).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import statistics
import subprocess
import sys
import time

from bench_graph import proc_cpu_s
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros.core.stats import percentile
from cip_ros.ros.qos import LOOP_PUBLISHER_QOS, LOOP_SUBSCRIBER_QOS
from cip_ros.ros.transport import choose_transport

HOPS = 5
RATE_HZ = 1000.0


def _topic(i: int) -> str:
    return f'ring/hop{i % HOPS}'


class Relay(Node):
    """Passes each message of hop ``i`` on to hop ``i + 1`` unchanged."""

    def __init__(self, i: int) -> None:
        super().__init__(f'relay{i}')
        self._pub = self.create_publisher(JointState, _topic(i + 1), LOOP_PUBLISHER_QOS)
        self.create_subscription(JointState, _topic(i), self._pub.publish,
                                 LOOP_SUBSCRIBER_QOS)


class Source(Node):
    """Publishes hop 0 at RATE_HZ, takes the ring's replies, counts and times them."""

    def __init__(self, seconds: float, subscribers: int) -> None:
        super().__init__('source')
        self._pub = self.create_publisher(JointState, _topic(1), LOOP_PUBLISHER_QOS)
        self.create_subscription(JointState, _topic(0), self._on_reply, LOOP_SUBSCRIBER_QOS)
        self._msg = JointState(name=['cart', 'pendulum'], position=[0.0, 0.0])
        self._seconds, self._subscribers = seconds, subscribers
        self.latencies_ns: list[int] = []
        self.ticks = self.applied = 0
        self._received = self._seen = 0
        self._start_ns: int | None = None
        self.cpu0 = self.cpu1 = self.t0 = self.t1 = 0.0
        self.done = False
        self.create_timer(1.0 / RATE_HZ, self._tick)

    def _on_reply(self, msg: JointState) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.latencies_ns.append(time.time_ns() - stamp)
        self._received += 1

    def _tick(self) -> None:
        if self.done or self._pub.get_subscription_count() < self._subscribers:
            return
        if self._start_ns is None and self._received:  # the ring is connected
            self._start_ns = time.monotonic_ns()
        elapsed_s = 0.0 if self._start_ns is None else (time.monotonic_ns()
                                                         - self._start_ns) * 1e-9
        if elapsed_s > 1.0:  # the first second after the first reply is not counted
            self.ticks += 1
            if self._received != self._seen:
                self.applied += 1
            if not self.t0 and elapsed_s > 1.0 + self._seconds / 3:
                self.t0, self.cpu0 = time.perf_counter(), time.process_time()
            if not self.t1 and elapsed_s > 1.0 + 2 * self._seconds / 3:
                self.t1, self.cpu1 = time.perf_counter(), time.process_time()
        else:
            self.latencies_ns.clear()
        self._seen = self._received
        if elapsed_s > 1.0 + self._seconds:
            self.done = True
            return
        now = time.time_ns()
        self._msg.header.stamp.sec, self._msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
        self._pub.publish(self._msg)


def _spin(nodes: list[Node], until: Source | None) -> None:
    executor = EventsExecutor()
    for node in nodes:
        executor.add_node(node)
    try:
        while rclpy.ok() and not (until is not None and until.done):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass


def _figures(source: Source, cpu_cores: float) -> dict[str, float]:
    return {'applied': source.applied / max(1, source.ticks),
            'latency_median_ms': percentile(source.latencies_ns, 50.0) * 1e-6,
            'latency_p99_ms': percentile(source.latencies_ns, 99.0) * 1e-6,
            'cpu_cores': cpu_cores}


class LockstepSource(Node):
    """Sends hop 0 again as soon as the reply to the last one is back; counts the steps."""

    def __init__(self, seconds: float) -> None:
        super().__init__('source')
        self._pub = self.create_publisher(JointState, _topic(1), LOOP_PUBLISHER_QOS)
        self.create_subscription(JointState, _topic(0), self._on_reply, LOOP_SUBSCRIBER_QOS)
        self._msg = JointState(name=['cart', 'pendulum'], position=[0.0, 0.0])
        self._seconds = seconds
        self.steps = 0
        self.t0 = self.t1 = self.cpu0 = self.cpu1 = 0.0
        self.done = False
        self._kick = self.create_timer(0.05, self._start)

    def _start(self) -> None:
        if self._pub.get_subscription_count() >= 1:
            self._kick.cancel()
            self.t0, self.cpu0 = time.perf_counter(), time.process_time()
            self._send()

    def _send(self) -> None:
        self._msg.header.stamp.nanosec = self.steps % 1_000_000_000
        self._pub.publish(self._msg)

    def _on_reply(self, msg: JointState) -> None:
        self.steps += 1
        if time.perf_counter() - self.t0 >= self._seconds:
            self.t1, self.cpu1 = time.perf_counter(), time.process_time()
            self.done = True
            return
        self._send()


def run_lockstep(seconds: float) -> dict[str, float]:
    """The composed ring, each step sent when the last one is back."""
    rclpy.init()
    try:
        source = LockstepSource(seconds)
        _spin([source, *(Relay(i) for i in range(1, HOPS))], source)
        wall = source.t1 - source.t0
        return {'steps_per_s': source.steps / wall,
                'speed_x_at_1kHz': source.steps / wall / RATE_HZ,
                'cpu_us_per_step': (source.cpu1 - source.cpu0) / source.steps * 1e6}
    finally:
        rclpy.try_shutdown()


def run_composed(seconds: float) -> dict[str, float]:
    rclpy.init()
    try:
        source = Source(seconds, 1)
        _spin([source, *(Relay(i) for i in range(1, HOPS))], source)
        return _figures(source, (source.cpu1 - source.cpu0) / (source.t1 - source.t0))
    finally:
        rclpy.try_shutdown()


def run_processes(seconds: float) -> dict[str, float]:
    relays = [subprocess.Popen([sys.executable, __file__, '--role', str(i)])
              for i in range(1, HOPS)]
    rclpy.init()
    try:
        source = Source(seconds, 1)
        pids = [p.pid for p in relays]
        marks: list[float] = []
        executor = EventsExecutor()
        executor.add_node(source)
        while not source.done:
            executor.spin_once(timeout_sec=0.1)
            if source.t0 and not marks:
                marks.append(proc_cpu_s(pids))
            if source.t1 and len(marks) == 1:
                marks.append(proc_cpu_s(pids))
        relay_cores = (marks[1] - marks[0]) / (source.t1 - source.t0)
        own_cores = (source.cpu1 - source.cpu0) / (source.t1 - source.t0)
        return _figures(source, relay_cores + own_cores)
    finally:
        for p in relays:
            p.send_signal(signal.SIGINT)
        for p in relays:
            p.wait(timeout=20)
        rclpy.try_shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=3)
    parser.add_argument('--seconds', type=float, default=10.0)
    parser.add_argument('--layout', choices=('processes', 'composed'), default='processes')
    parser.add_argument('--lockstep', action='store_true',
                        help='composed, as fast as it goes (steps per second)')
    parser.add_argument('--role', type=int, help=argparse.SUPPRESS)  # a relay process
    args = parser.parse_args()
    level, transport = choose_transport(os.environ)
    if args.role is None and level >= logging.INFO:
        print(transport, file=sys.stderr)
    if args.role is not None:
        rclpy.init()
        try:
            _spin([Relay(args.role)], None)
        finally:
            rclpy.try_shutdown()
        return
    os.environ['ROS_DOMAIN_ID'] = str(90 + os.getpid() % 10)
    run = run_lockstep if args.lockstep else \
        run_processes if args.layout == 'processes' else run_composed
    rows = [run(args.seconds) for _ in range(args.runs)]
    how = 'composed, lock-step' if args.lockstep else f'{args.layout}, {RATE_HZ:g} Hz'
    print(f'ring of {HOPS} do-nothing nodes, {how}, {args.seconds:g} s')
    for key in rows[0]:
        values = [r[key] for r in rows]
        print(f'  {key}: {", ".join(f"{v:.4g}" for v in values)}; '
              f'median {statistics.median(values):.4g}')


if __name__ == '__main__':
    main()
