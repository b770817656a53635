"""Run the simulated rig with nodes of one's own, record it, and read the bag.

:func:`run_graph` starts ``sim_graph --record`` (plant_sim, the recorder and the loop nodes
one does not replace, composed in one process) in a ROS domain of its own, runs the test's
own rclpy nodes in this process on that domain and its executables (a C++ node of another
package, a ``ros2 run`` command line) as processes, waits for the scenario's end, tears
everything down, also on a failure or a timeout, and returns a :class:`RunResult`.

In lock-step the plant sends the next sample only when the stepper command for the
current one has come back, so a stand-in must answer every sample, once, stamped with the
sample's stamp (docs/testing.md). A probe in this process follows the stamps along the
chain; a sample that waits for its answer longer than ``answer_timeout_s`` ends the run,
and the failure names the topic that went silent and the sample.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
import contextlib
from dataclasses import dataclass, field
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from typing import Any

from cip_ros.core.config import LOOP
from cip_ros.graph.description import yaml_value
from cip_ros.graph.topics import LOOP_TOPICS, NAMESPACE, resolve
from cip_ros.ros.domains import DomainClashError, reserve_domain
from cip_ros.testing.results import config_of, RunFailedError, RunResult

START_S = 90.0
"""Longest start of the graph process on a loaded machine (imports, discovery)."""
STOP_S = 10.0
"""How long a stopped process may take to end before it is killed."""
CHAIN = ('encoder/counts', 'joint_states', 'state_estimate', 'command', 'stepper/command')
"""The topics of one sample's chain, in order, for naming the one that went silent."""
DISCOVERY_S = 1.0
"""How long the probe looks for other nodes on the run's domain before anything starts."""
DOMAINS_VARIABLE = 'CIP_ROS_TEST_DOMAINS'
"""The environment variable with the ROS domains runs may take (``first-last``)."""
DEFAULT_DOMAINS = (1, 101)
"""Domain 0 is every ROS machine's default; above 101 Linux's ephemeral ports may clash."""
MAX_ANSWER_TIMEOUT_S = 3000.0
STALL_MARGIN_S = 5.0
"""plant_sim's own stall limit is this much longer, so the fixture names the silent topic."""
OWNER = {'joint_states': 'encoder_driver', 'state_estimate': 'state_estimator',
         'command': 'controller', 'stepper/command': 'stepper_driver'}


@dataclass(frozen=True)
class GraphSpec:
    """What to run.

    Attributes
    ----------
    without : tuple of str
        The project's loop nodes to leave out (the test's nodes take their place).
    nodes : sequence of callable
        Factories of the test's own rclpy nodes, called with the keyword ``context``.
    executables : sequence of sequence of str
        Command lines of processes of the test's own (they get ROS_DOMAIN_ID).
    parameters : mapping
        Parameters for the project's nodes (``-p`` style), e.g. ``{'alpha': 0.3}``.
    params_files : sequence of Path
        Parameter files for the project's nodes, before ``parameters``.
    mode : str
        ``lockstep`` or ``realtime``.
    duration_s : float
        Simulated time of the run (s).
    timeout_s : float or None
        Longest wall time of the run after its start (default: from the mode and duration).
    answer_timeout_s : float
        Longest wall time a sample of the loop may wait for its answer on the next topic
        of its chain (a stand-in that does not answer fails the run after this long).
    """

    without: tuple[str, ...] = ()
    nodes: Sequence[Callable[..., Any]] = ()
    executables: Sequence[Sequence[str]] = ()
    parameters: Mapping[str, Any] = field(default_factory=dict)
    params_files: Sequence[Path] = ()
    mode: str = 'lockstep'
    duration_s: float = 5.0
    timeout_s: float | None = None
    answer_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if self.mode not in ('lockstep', 'realtime'):
            raise ValueError(f"mode = {self.mode!r}: expected 'lockstep' or 'realtime'")
        if not self.duration_s > 0.0:
            raise ValueError(f'duration_s = {self.duration_s!r}: must be > 0 s')
        if not 0.0 < self.answer_timeout_s <= MAX_ANSWER_TIMEOUT_S:
            raise ValueError(f'answer_timeout_s = {self.answer_timeout_s!r}: must be in '
                             f'(0, {MAX_ANSWER_TIMEOUT_S:g}] s')

    def wall_limit_s(self) -> float:
        """How long the run may take once started."""
        if self.timeout_s is not None:
            return self.timeout_s
        return START_S + (3.0 if self.mode == 'realtime' else 1.0) * self.duration_s + 30.0


def _executable(name: str) -> list[str]:
    script = Path(sys.executable).parent / name
    return [str(script)] if script.exists() else [sys.executable, '-m', f'cip_ros.nodes.{name}']


def graph_command(spec: GraphSpec, bag: Path) -> list[str]:
    """The composed graph's command line."""
    unknown = [n for n in spec.without if n not in LOOP]
    if unknown:
        raise ValueError(f'without = {unknown}: only loop nodes can be replaced '
                         f'({", ".join(LOOP)})')
    params: dict[str, Any] = {'mode': spec.mode, 'sim.duration_s': spec.duration_s,
                              'recorder.bag_path': str(bag),
                              'safety.stall_timeout_s': spec.answer_timeout_s + STALL_MARGIN_S,
                              **spec.parameters}
    command = [*_executable('sim_graph'), '--record']
    if spec.without:
        command += ['--without', ','.join(spec.without)]
    command += ['--ros-args']
    for path in spec.params_files:
        command += ['--params-file', str(path)]
    for key, value in params.items():
        command += ['-p', f'{key}:={yaml_value(value)}']
    return command


def domain_range(environ: Mapping[str, str] = os.environ) -> tuple[int, int]:
    """The first and last ROS domain runs may take (from ``CIP_ROS_TEST_DOMAINS``)."""
    text = environ.get(DOMAINS_VARIABLE, '')
    if not text:
        return DEFAULT_DOMAINS
    first, _, last = text.partition('-')
    try:
        low, high = int(first), int(last or first)
    except ValueError:
        raise ValueError(f'{DOMAINS_VARIABLE}={text!r}: expected first-last, e.g. 1-101'
                         ) from None
    if not 0 <= low <= high <= 232:
        raise ValueError(f'{DOMAINS_VARIABLE}={text!r}: domains must satisfy 0 <= first <= '
                         f"last <= 232 (ROS_DOMAIN_ID's limit)")
    return low, high


def environment(domain: int) -> dict[str, str]:
    """The environment of the run's processes: its domain, discovery on this host."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    return env


@contextlib.contextmanager
def _processes(commands: Sequence[Sequence[str]], env: dict[str, str],
               folder: Path) -> Iterator[list[subprocess.Popen[bytes]]]:
    """Start ``commands``, each logging into ``folder``; stop them after the block."""
    started: list[subprocess.Popen[bytes]] = []
    try:
        for i, command in enumerate(commands):
            log = (folder / f'process{i}.log').open('wb')
            started.append(subprocess.Popen(list(command), env=env, stdout=log,
                                            stderr=subprocess.STDOUT))
        yield started
    finally:
        for process in started:
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        deadline = time.monotonic() + STOP_S
        for process in started:
            try:
                process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


class _ChainWatch:
    """The newest stamp on each topic of a sample's chain, and since when each one waits."""

    def __init__(self) -> None:
        self.newest = dict.fromkeys(CHAIN, -1)
        self._behind_since: dict[str, float] = {}

    def seen(self, topic: str, data: bytes) -> None:
        from cip_ros.graph.wire import leading_stamp_ns
        with contextlib.suppress(Exception):  # the graph's nodes judge bad messages
            self.newest[topic] = max(self.newest[topic], leading_stamp_ns(data))

    def silent(self, now: float, timeout_s: float) -> tuple[str, int] | None:
        """The first chain topic behind the encoder for longer than ``timeout_s``."""
        last = self.newest[CHAIN[0]]
        if last < 0:
            return None
        for topic in CHAIN[1:]:
            if self.newest[topic] >= last:
                self._behind_since.pop(topic, None)
                continue
            since = self._behind_since.setdefault(topic, now)
            if now - since > timeout_s:
                return topic, last
        return None


@contextlib.contextmanager
def _test_side(factories: Sequence[Callable[..., Any]], domain: int,
               watch: _ChainWatch) -> Iterator[None]:
    """The test's rclpy nodes, and a probe of the chain, on ``domain`` in a thread."""
    try:
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental.events_executor import EventsExecutor
        from rclpy.node import Node
    except ImportError as err:
        raise RunFailedError(f'cip_ros.testing needs rclpy, the ROS 2 client library, which '
                             f'is not installed ({err}): source a ROS 2 installation, or '
                             f'pip install the ROS 2 wheels (README)') from err
    from cip_ros.ros.base import interface_class
    from cip_ros.ros.qos import RECORDER_QOS
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    probe = Node('cip_ros_testing_probe', namespace=NAMESPACE, context=context)
    try:
        _refuse_a_busy_domain(probe, domain)
    except DomainClashError:
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
        raise
    for topic in CHAIN:
        declared = next(t for t in LOOP_TOPICS if t.name == topic)
        probe.create_subscription(interface_class(declared.msgtype), topic,
                                  lambda data, t=topic: watch.seen(t, data), RECORDER_QOS,
                                  raw=True)
    nodes = [probe, *(make(context=context) for make in factories)]
    executor = EventsExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.05)
    thread = threading.Thread(target=spin, name='cip_ros.testing nodes', daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=STOP_S)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def _refuse_a_busy_domain(probe: Any, domain: int) -> None:
    """Raise DomainClashError when nodes of someone else's are on ``domain``.

    A lock-step graph that shares its domain takes the other's samples for its own; a run
    that starts there fails in ways that name neither the domain nor the other nodes.
    """
    deadline = time.monotonic() + DISCOVERY_S
    while time.monotonic() < deadline:
        others = sorted(f'{ns.rstrip("/")}/{name}'
                        for name, ns in probe.get_node_names_and_namespaces()
                        if name != probe.get_name())
        if others:
            raise DomainClashError(
                f'ROS domain {domain} already has nodes of another run: {", ".join(others)}; '
                f'stop them, or give the runs other domains with {DOMAINS_VARIABLE}=first-last')
        time.sleep(0.05)


def _wait(graph: subprocess.Popen[bytes], spec: GraphSpec,
          watch: _ChainWatch) -> int | tuple[str, int] | None:
    """The graph's exit code; a silent topic and sample; or None when time ran out."""
    deadline = time.monotonic() + spec.wall_limit_s()
    while time.monotonic() < deadline:
        code = graph.poll()
        if code is not None:
            return code
        silent = watch.silent(time.monotonic(), spec.answer_timeout_s)
        if silent is not None:
            return silent
        time.sleep(0.05)
    return None


def run_graph(spec: GraphSpec, folder: Path, domain: int | None = None) -> RunResult:
    """Run ``spec`` with its bag and logs in ``folder``; the run's result.

    Raises RunFailedError when the graph does not start, does not end in time, a stand-in
    does not answer a sample (naming the topic and the sample), or no bag is left;
    DomainClashError when no domain is free or another run's nodes are on the one given.
    """
    folder.mkdir(parents=True, exist_ok=True)
    bag = folder / 'bag'
    if domain is None:
        first, last = domain_range()
        domain = reserve_domain(first, last - first + 1, os.getpid())
    env = environment(domain)
    watch = _ChainWatch()
    with _test_side(spec.nodes, domain, watch), _processes(spec.executables, env, folder):
        with (folder / 'graph.log').open('wb') as log:
            graph = subprocess.Popen(graph_command(spec, bag), env=env, stdout=log,
                                     stderr=subprocess.STDOUT)
        try:
            outcome = _wait(graph, spec, watch)
        finally:
            _stop(graph)
    text = '\n'.join(p.read_text(errors='replace') for p in sorted(folder.glob('*.log')))
    if outcome is None:
        raise RunFailedError(f'the run did not end within {spec.wall_limit_s():g} s of wall '
                             f'time (bag kept at {bag})\n{_tail(text)}')
    if isinstance(outcome, tuple):
        topic, stamp_ns = outcome
        return _silent(topic, stamp_ns, spec, bag, text)
    if not (bag / 'metadata.yaml').is_file():
        raise RunFailedError(f'the graph recorded no complete bag (exit code {outcome}; bag '
                             f'folder {bag})\n{_tail(text)}')
    config = config_of(list(spec.params_files), dict(spec.parameters))
    return RunResult.read(bag, outcome, text, config)


def _stop(graph: subprocess.Popen[bytes]) -> None:
    if graph.poll() is None:
        graph.send_signal(signal.SIGINT)
        try:
            graph.wait(timeout=STOP_S)
        except subprocess.TimeoutExpired:
            graph.kill()
            graph.wait()


def _silent(topic: str, stamp_ns: int, spec: GraphSpec, bag: Path, log: str) -> RunResult:
    dt_ns = 1_000_000  # the graph's default 1 kHz; the sample's index is its stamp / dt
    rate = spec.parameters.get('sample_rate_hz')
    if rate:
        dt_ns = round(1e9 / float(rate))
    name = resolve(next(t for t in LOOP_TOPICS if t.name == topic), NAMESPACE)
    raise RunFailedError(
        f'no {name} for sample {stamp_ns // dt_ns} within {spec.answer_timeout_s:g} s: its '
        f'publisher ({OWNER.get(topic, "a stand-in")} or the test\'s stand-in) did not answer '
        f'(bag kept at {bag})\n{_tail(log)}')


def _tail(text: str, lines: int = 12) -> str:
    return '\n'.join(text.strip().splitlines()[-lines:])
