"""Helpers of the node and graph tests: probe nodes, domain isolation, process runs.

Run as a script, it composes the named nodes in one process, as the fault tests start
the rig (``python graph_tools.py plant_sim encoder_driver stepper_driver --ros-args ...``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
import os
from pathlib import Path
import subprocess
import sys
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.node import Node
from rclpy.serialization import serialize_message
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from cip_ros.core.errors import MessageError
from cip_ros.core.health import HealthReport
from cip_ros.ros.conversions import AccelIn, msg_to_health, ns_to_stamp, StateIn, StepperIn
from cip_ros.ros.domains import reserve_domain
from cip_ros.ros.qos import RECORDER_QOS

ROOT = Path(__file__).resolve().parents[1]
_next_domain = [os.getpid() % 90]


RETRIES: dict[str, list[str]] = {}
"""Start-ups tried again, by the test that needed them: reported by conftest.py."""
MAX_RETRIES_PER_TEST = 1
"""A test that needed more retries than this fails the run (conftest.py)."""


def _current_test() -> str:
    return os.environ.get('PYTEST_CURRENT_TEST', 'outside a test').rsplit(' ', 1)[0]


def note_retry(reason: str) -> None:
    """Record that the running test starts its graph once more, and why."""
    test = _current_test()
    RETRIES.setdefault(test, []).append(reason)
    print(f'\n{test}: {reason}; starting once more', file=sys.stderr)


def retries_left() -> int:
    """How many more retries the running test may note before it fails the run."""
    return MAX_RETRIES_PER_TEST - len(RETRIES.get(_current_test(), []))


@contextlib.contextmanager
def ros_context(domain_id: int) -> Iterator[Context]:
    """An rclpy context of its own on ``domain_id``."""
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def fresh_domain_id() -> int:
    """A ROS_DOMAIN_ID in 10-99 that no other test of this run or another run uses."""
    _next_domain[0] += 1
    return reserve_domain(10, 90, _next_domain[0])


_next_private = [(os.getpid() * 7) % 130]


def private_domain_id() -> int:
    """A ROS_DOMAIN_ID in 100-229, away from ``fresh_domain_id``'s 10-99, held as that is.

    Graph tests of other suites may run at the same time on the same network.
    """
    _next_private[0] += 1
    return reserve_domain(100, 130, _next_private[0])


LOCAL_DISCOVERY = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
"""Environment that keeps DDS discovery on this host."""


def _ns(msg: JointState | AccelStamped) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def joints_cdr(names: list[str], position: list[float], velocity: list[float] | None = None,
               stamp_ns: int = 0) -> bytes:
    """A serialised JointState, as a raw subscription hands it (or a publisher takes it)."""
    msg = JointState(name=names, position=position, velocity=velocity or [])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return bytes(serialize_message(msg))


def accel_cdr(value: float, stamp_ns: int) -> bytes:
    """A serialised AccelStamped with ``accel.linear.x = value``."""
    msg = AccelStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.accel.linear.x = value
    return bytes(serialize_message(msg))


class Probe(Node):
    """Records ground truth and commands by sample stamp.

    It subscribes to the encoder counts too, so the plant can wait for it
    (sim.wait_for_subscribers = 2).
    """

    def __init__(self, on_command: Callable[[Probe, int, float], None] | None = None,
                 context: Context | None = None) -> None:
        super().__init__('probe', namespace='/cip', context=context)
        self.truth: dict[int, tuple[float, float, float, float]] = {}
        self.commands: dict[int, float] = {}
        self.counts = 0
        self._on_command = on_command
        # Raw, read as the nodes read them: this probe shares the graph's process.
        self._truth_in, self._command_in = StateIn(), AccelIn()
        self.create_subscription(JointState, 'ground_truth/state', self._truth, RECORDER_QOS,
                                 raw=True)
        self.create_subscription(AccelStamped, 'command', self._command, RECORDER_QOS, raw=True)
        self.create_subscription(JointState, 'encoder/counts', self._count, RECORDER_QOS,
                                 raw=True)

    def _truth(self, data: bytes) -> None:
        stamp_ns, state = self._truth_in.read(data)
        self.truth[stamp_ns] = (state[0], state[1], state[2], state[3])

    def _command(self, data: bytes) -> None:
        stamp_ns, value = self._command_in.read(data)
        self.commands[stamp_ns] = value
        if self._on_command is not None:
            self._on_command(self, len(self.commands), value)

    def _count(self, data: bytes) -> None:
        self.counts += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps in s, true states (N, 4), commands (M,)) in stamp order."""
        keys = sorted(self.truth)
        cmd = np.array([self.commands[k] for k in sorted(self.commands)])
        return (np.array(keys) * 1e-9, np.array([self.truth[k] for k in keys]), cmd)


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment of a graph process on its own domain."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def start(executable: str | Path, args: list[str], domain_id: int,
          log: Path) -> subprocess.Popen[bytes]:
    """Start an executable (a path, or a console script of this venv)."""
    path = Path(executable)
    if not path.is_absolute():
        path = Path(sys.executable).parent / executable
    handle = log.open('wb')
    return subprocess.Popen([str(path), *args], env=ros_env(domain_id), stdout=handle,
                            stderr=subprocess.STDOUT)


def stop_all(processes: list[subprocess.Popen[bytes]], timeout: float = 10.0) -> None:
    """SIGINT, then SIGKILL what is still running."""
    for p in processes:
        if p.poll() is None:
            p.send_signal(2)
    deadline = time.monotonic() + timeout
    for p in processes:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


# Fault tests on a running graph ------------------------------------------------------

def start_composed(nodes: list[str], args: list[str], domain_id: int,
                   log: Path) -> subprocess.Popen[bytes]:
    """Start the named nodes in one process (``python graph_tools.py NODE... --ros-args``)."""
    handle = log.open('wb')
    return subprocess.Popen([sys.executable, str(Path(__file__)), *nodes, *args],
                            env=ros_env(domain_id), stdout=handle, stderr=subprocess.STDOUT)


def _compose_main(argv: list[str]) -> int:
    import importlib

    from cip_ros.graph.description import CLASSES
    from cip_ros.nodes.plant_sim import PlantSim
    from cip_ros.ros.spin import spin_nodes

    cut = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    classes = []
    for name in argv[:cut]:
        module, cls = CLASSES[name].split(':')
        classes.append(getattr(importlib.import_module(module), cls))

    def finished(nodes: Sequence[Node]) -> Future[bool] | None:
        plants = [n for n in nodes if isinstance(n, PlantSim)]
        return plants[0].finished if plants else None

    return spin_nodes(classes, ['graph_tools', *argv[cut:]], until=finished, fresh_process=True)


def spin_until(executor: Executor, condition: Callable[[], bool], timeout_s: float) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout_s`` has passed."""
    never: Future[bool] = Future()
    deadline = time.monotonic() + timeout_s
    while not condition():
        left = deadline - time.monotonic()
        if left <= 0.0:
            return False
        executor.spin_until_future_complete(never, timeout_sec=min(0.01, left))
    return True


def spin_for(executor: Executor, seconds: float) -> None:
    """Process callbacks for ``seconds``."""
    spin_until(executor, lambda: False, seconds)


def call(executor: Executor, future: Future[Any], timeout_s: float = 5.0) -> Any:
    """Wait for a service or parameter future and return its result."""
    assert spin_until(executor, future.done, timeout_s), 'no answer in time'
    return future.result()


class FaultProbe(Node):
    """Watches a running graph: ground truth, commands, pulses, diagnostics; arms, disarms.

    Its encoder/counts subscription (raw, so cheap) is made only by ``open_gate``, once
    the loop is connected: a plant waiting for it then starts with every node up; the
    plant counts it only before its first sample, so ``close_gate`` drops it again.
    ``watch_outputs`` records the stamps of the stepper driver's outputs for a while.
    Every subscription at 1 kHz costs this process CPU that the loop's processes, on
    two cores, may then miss.
    """

    def __init__(self, context: Context) -> None:
        super().__init__('fault_probe', namespace='/cip', context=context)
        self.truth: list[tuple[int, float, float, float, float]] = []
        self.commands: list[tuple[int, int, float]] = []  # stamp, received (wall ns), value
        self.pulse_stamps: list[int] = []
        self.applied_stamps: list[int] = []
        self.reports: list[tuple[int, HealthReport]] = []  # received (wall ns), report
        self._gate: Any = None
        self._outputs: list[Any] = []
        self.create_subscription(JointState, 'ground_truth/state', self._truth, RECORDER_QOS)
        self._accel_in, self._applied_in, self._stepper_in = AccelIn(), AccelIn(), StepperIn()
        self.create_subscription(AccelStamped, 'command', self._command, RECORDER_QOS, raw=True)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._diagnostics, 100)
        self.arm_client = self.create_client(Trigger, 'controller/arm')
        self.disarm_client = self.create_client(Trigger, 'controller/disarm')
        self.push_pub = self.create_publisher(Float64, 'push', 10)

    def _truth(self, m: JointState) -> None:
        self.truth.append((_ns(m), m.position[0], m.velocity[0], m.position[1],
                           m.velocity[1]))

    # Only what a consumer would accept is recorded: a test's own malformed messages on
    # these topics are not outputs of the graph.
    def _command(self, data: bytes) -> None:
        with contextlib.suppress(MessageError):
            stamp_ns, value = self._accel_in.read(data)
            self.commands.append((stamp_ns, time.time_ns(), value))

    def _pulses(self, data: bytes) -> None:
        with contextlib.suppress(MessageError):
            self.pulse_stamps.append(self._stepper_in.read(data)[0])

    def _applied(self, data: bytes) -> None:
        with contextlib.suppress(MessageError):
            self.applied_stamps.append(self._applied_in.read(data)[0])

    def _diagnostics(self, m: DiagnosticArray) -> None:
        now = time.time_ns()
        self.reports.extend((now, r) for r in msg_to_health(m))

    def loop_connected(self) -> bool:
        """Every loop topic has its publisher and its subscriber, the arm service is up."""
        topics = ('joint_states', 'state_estimate', 'command', 'stepper/applied_acceleration',
                  'stepper/command')
        return (all(self.count_publishers(f'/cip/{t}') >= 1
                    and self.count_subscribers(f'/cip/{t}') >= 1 + self._own(t) for t in topics)
                and self.arm_client.service_is_ready())

    def _own(self, topic: str) -> int:
        name = f'/cip/{topic}'
        return sum(1 for s in self.subscriptions if s.topic_name == name)

    def open_gate(self) -> None:
        """Subscribe to encoder/counts: the plant counts this subscriber before it starts."""
        if self._gate is None:
            self._gate = self.create_subscription(JointState, 'encoder/counts',
                                                  lambda data: None, RECORDER_QOS, raw=True)

    def close_gate(self) -> None:
        """Drop the encoder/counts subscription (once the plant runs)."""
        if self._gate is not None:
            self.destroy_subscription(self._gate)
            self._gate = None

    def watch_outputs(self, on: bool) -> None:
        """Start or stop recording the stamps of stepper/command and the applied acceleration."""
        if on and not self._outputs:
            self._outputs = [
                self.create_subscription(JointState, 'stepper/command', self._pulses,
                                         RECORDER_QOS, raw=True),
                self.create_subscription(AccelStamped, 'stepper/applied_acceleration',
                                         self._applied, RECORDER_QOS, raw=True)]
        elif not on:
            for sub in self._outputs:
                self.destroy_subscription(sub)
            self._outputs = []

    def outputs_matched(self) -> bool:
        """The output subscriptions have their publisher."""
        return bool(self._outputs) and all(s.get_publisher_count() >= 1 for s in self._outputs)

    def report(self, node: str, since_ns: int = 0) -> HealthReport | None:
        """The newest report of ``node`` (e.g. '/cip/controller'), received after ``since_ns``."""
        for received, r in reversed(self.reports):
            if received < since_ns:
                return None
            if dict(r.values).get('node') == node:
                return r
        return None

    def truth_array(self) -> np.ndarray:
        """Ground truth (N, 5): stamp (ns), x, x_dot, theta, theta_dot."""
        return np.array(self.truth, dtype=float).reshape(-1, 5)


def stop_time_s(truth: np.ndarray, since_ns: int) -> float:
    """Time from ``since_ns`` to the ground-truth sample after which the cart stands still."""
    after = truth[truth[:, 0] >= since_ns]
    assert len(after), 'no ground truth after the fault'
    moving = np.nonzero(after[:, 2] != 0.0)[0]
    first_still = 0 if len(moving) == 0 else moving[-1] + 1
    assert first_still < len(after), 'the cart still moved at the last sample'
    return float((after[first_still, 0] - since_ns) * 1e-9)


def thread_names(pid: int) -> set[str]:
    """Names of a process's threads; Fast DDS names its transports' dds.udp.*, dds.shm.*."""
    names = set()
    for task in Path(f'/proc/{pid}/task').iterdir():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            names.add((task / 'comm').read_text().strip())
    return names


def fastdds_transports(names: set[str]) -> set[str]:
    """Fast DDS transports ('udp', 'shm') running in a process, from its thread names."""
    return {kind for kind in ('udp', 'shm') if any(n.startswith(f'dds.{kind}') for n in names)}


def fastdds_shm_clean() -> None:
    """Remove the shared-memory files Fast DDS leaves behind after a SIGKILL (zombies only).

    Runs the ``fastdds shm clean`` logic (a segment goes only when no process holds its
    lock file); the ``fastdds`` front end itself wants ``psutil`` for other commands.
    """
    tools = Path(sys.executable).parents[1] / 'tools' / 'fastdds'
    if (tools / 'shm' / 'clean.py').is_file():
        subprocess.run([sys.executable, '-c', 'import sys; sys.path.insert(0, sys.argv[1]); '
                        'from shm.clean import Clean; Clean().run(False)', str(tools)],
                       capture_output=True, timeout=30, check=False)


if __name__ == '__main__':
    raise SystemExit(_compose_main(sys.argv[1:]))
