"""Hostile inputs: no accepted value, message or signal may kill the loop.

Each class of input is tried beyond single values: every numeric parameter of every node
at extreme finite values, at start and on a running graph; inputs the loop trusts (pushes,
stepper totals, future stamps); foreign commanders; floods; signals; bad files; the
offline tools' arguments. In every case the outcome is a one-line rejection, a loop that
keeps running, or a cart stopped by the safety rules; never a dead process with the cart
moving, never a traceback for a user error.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
import signal
import subprocess
import sys
import textwrap
import time
from typing import Any

from geometry_msgs.msg import AccelStamped
from graph_tools import (
    accel_cdr,
    fresh_domain_id,
    joints_cdr,
    private_domain_id,
    Probe,
    ros_context,
    ros_env,
    spin_for,
    spin_until,
)
import numpy as np
import pytest
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64

from cip_ros.core.config import ALL_SPECS, Config, ParameterSpec
from cip_ros.core.errors import ConfigError
from cip_ros.core.records import StepperCommand
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.scenarios import Scenario
from cip_ros.graph.description import GraphArguments
from cip_ros.nodes.controller import ControllerNode
from cip_ros.nodes.encoder_driver import EncoderDriver
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.nodes.recorder import Recorder
from cip_ros.nodes.sim_graph import compose, plant_finished
from cip_ros.nodes.state_estimator import StateEstimator
from cip_ros.nodes.stepper_driver import StepperDriverNode
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.spin import spin_nodes

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
CLASSES: dict[str, type[CipNode]] = {
    'plant_sim': PlantSim, 'encoder_driver': EncoderDriver, 'state_estimator': StateEstimator,
    'controller': ControllerNode, 'stepper_driver': StepperDriverNode, 'recorder': Recorder}
EXTREME_FLOATS = (0.0, -0.0, 5e-324, 1e-300, -1e-300, 1e-9, 1e300, -1e300, 1.7e308, -1.7e308)
EXTREME_INTS = (0, -1, 1, 2**31, -(2**31), 2**62, -(2**62))


def _extremes(spec: ParameterSpec) -> list[Any]:
    if spec.kind == 'integer':
        return list(EXTREME_INTS)
    if spec.kind == 'double_array':
        return [[v] * (spec.length or 1) for v in EXTREME_FLOATS] + [
            [1e300, 0.0, 1e-300, 0.0, 1.0]]
    return list(EXTREME_FLOATS)


NUMERIC = [s for s in ALL_SPECS.values() if s.kind in ('double', 'integer', 'double_array')
           and any(n in CLASSES for n in s.nodes)]


@pytest.fixture(scope='module')
def context() -> Iterator[Any]:
    with ros_context(private_domain_id()) as ctx:
        yield ctx


@pytest.mark.parametrize('name', sorted(CLASSES))
def test_the_parameters_page_says_what_each_running_node_takes(
        name: str, context: Any, tmp_path: Path) -> None:
    """docs/parameters.md's "runtime" against each node: its descriptors and a change."""
    page = (ROOT / 'docs' / 'parameters.md').read_text()
    line = next(x for x in page.splitlines() if x.startswith(f'- **{name}**'))
    overrides = [Parameter('recorder.bag_path', value=str(tmp_path / 'b'))] \
        if name == 'recorder' else []
    node = CLASSES[name](context=context, namespace='/cip', parameter_overrides=overrides)
    try:
        live = line.split('changes taken at run time: ')[1].split('; read-only: ')[0]
        for spec in (s for s in ALL_SPECS.values() if name in s.nodes):
            descriptor = node.describe_parameter(spec.name)
            assert descriptor.read_only == (f'`{spec.name}`' not in live), spec.name
        if name == 'plant_sim':  # changes the page used to list as taken
            for key in ('safety.end_stop_m', 'safety.stall_timeout_s', 'plant.gravity_m_s2'):
                value = node.get_parameter(key).value
                assert not node.set_parameters([Parameter(key, value=value)])[0].successful
    finally:
        node.destroy_node()


@pytest.mark.parametrize('spec', NUMERIC, ids=[s.name for s in NUMERIC])
def test_extreme_values_at_start_are_one_line_rejections_or_a_working_node(
        spec: ParameterSpec, context: Any, tmp_path: Path) -> None:
    for node_name in (n for n in spec.nodes if n in CLASSES):
        for value in _extremes(spec):
            overrides = [Parameter(spec.name, value=value)]
            if node_name == 'recorder':
                overrides.append(Parameter('recorder.bag_path', value=str(tmp_path / 'b')))
            try:
                node = CLASSES[node_name](context=context, namespace='/cip',
                                          parameter_overrides=overrides)
            except ConfigError as err:
                assert '\n' not in str(err) and spec.name.split('.')[-1] in str(err), err
                continue
            node.destroy_node()
            if node_name == 'recorder':
                for path in tmp_path.iterdir():
                    import shutil
                    shutil.rmtree(path)


def test_extreme_values_on_a_running_graph_never_stop_the_loop(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every numeric parameter of every loop node, set to each extreme and back, at once.

    All of it happens between two samples. An accepted change that is undone still leaves
    its mark (a redesigned controller takes over bumplessly, a redesigned estimator starts
    afresh), so the run is not the offline runner's any more; but no node may have caught
    an exception (a fault) on the way, and the loop must run on and keep the pendulum up.
    """
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    nodes: list[Node] = []
    outcomes: dict[str, int] = {'rejected': 0, 'accepted': 0}
    reasons: list[str] = []

    def sweep(probe: Probe, n: int, u: float) -> None:
        if n != 300:
            return
        for node in nodes[:5]:
            assert isinstance(node, CipNode)
            for spec in NUMERIC:
                if node.NAME not in spec.nodes:
                    continue
                before = node.get_parameter(spec.name).value
                for value in _extremes(spec):
                    result = node.set_parameters([Parameter(spec.name, value=value)])[0]
                    if result.successful:
                        outcomes['accepted'] += 1
                        undo = node.set_parameters([Parameter(spec.name, value=before)])[0]
                        assert undo.successful, (node.NAME, spec.name, undo.reason)
                    else:
                        outcomes['rejected'] += 1
                        reasons.append(result.reason)

    code = spin_nodes(compose(GraphArguments(), [lambda: Probe(on_command=sweep)], nodes),
                      ['--ros-args', '-p', 'sim.wait_for_subscribers:=2',
                       '-p', 'sim.duration_s:=3.0'], until=plant_finished)
    assert code == 0
    assert all(isinstance(n, CipNode) and n.fault is None for n in nodes[:5]), \
        [(n.get_name(), getattr(n, 'fault', None)) for n in nodes[:5]]
    assert outcomes['rejected'] > 100 and all(reason for reason in reasons)
    probe = nodes[5]
    assert isinstance(probe, Probe)
    _, truth, commands = probe.arrays()
    assert len(truth) == 3001 and len(commands) == 3001
    assert np.max(np.abs(truth[-500:, 2])) < 0.05


def test_inputs_the_loop_trusts_are_bounded_and_future_stamps_rejected(
        monkeypatch: pytest.MonkeyPatch, stabilization: Scenario) -> None:
    """A huge push, a teleporting stepper total, future stamps: rejected, nothing stalls.

    They go into every consumer of a lock-step run, and the run stays bit-identical.
    """
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    nodes: list[Node] = []

    def inject(probe: Probe, n: int, u: float) -> None:
        if n not in (200, 400):
            return
        current = max(probe.commands)
        future = current + 10_000_000_000  # 10 s ahead of the newest sample
        by_class = {type(x): x for x in nodes[:5]}
        plant = by_class[PlantSim]
        plant._on_push(serialize_message(Float64(data=1e308)))
        plant._on_command(serialize_message(conv.stepper_to_msg(
            StepperCommand(0.0, 10**9, 0.0, False, False),
            conv.ns_to_stamp(plant.session.stamp_ns))))
        by_class[StateEstimator]._on_applied(accel_cdr(5.0, future))
        by_class[StateEstimator]._on_positions(joints_cdr(['cart', 'pendulum'], [0.0, 0.0],
                                                       stamp_ns=future))
        by_class[ControllerNode]._on_state(joints_cdr(['cart', 'pendulum'], [0.0, 0.0],
                                                   [0.0, 0.0], stamp_ns=future))
        by_class[StepperDriverNode]._on_command(accel_cdr(15.0, future))
        by_class[EncoderDriver].source._on_data(joints_cdr(['cart_encoder', 'pendulum_encoder'],
                                                       [0.0, 0.0], stamp_ns=future))

    code = spin_nodes(compose(GraphArguments(), [lambda: Probe(on_command=inject)], nodes),
                      ['--ros-args', '-p', 'sim.wait_for_subscribers:=2',
                       '-p', 'sim.duration_s:=1.0'], until=plant_finished)
    assert code == 0
    probe = nodes[5]
    assert isinstance(probe, Probe)
    _, truth, commands = probe.arrays()
    ref = run_closed_loop(Config(), stabilization, duration_s=1.0)
    np.testing.assert_array_equal(truth, ref.true_state)
    np.testing.assert_array_equal(commands, ref.command_m_s2)
    rejected = {type(x).__name__: x.log.rejected for x in nodes[:5] if isinstance(x, CipNode)}
    assert rejected == {'PlantSim': 4, 'EncoderDriver': 2, 'StateEstimator': 4,
                        'ControllerNode': 2, 'StepperDriverNode': 2}, rejected


class _Foreign(Node):
    """A second commander: 15 m/s^2 at 1 kHz, stamped now (no sample of the loop)."""

    def __init__(self, context: Any) -> None:
        super().__init__('foreign_commander', namespace='/cip', context=context)
        self.pub = self.create_publisher(AccelStamped, 'command', 10)
        self.create_timer(0.001, lambda: self.pub.publish(accel_cdr(15.0, time.time_ns())))


def _realtime_rig(context: Any) -> list[CipNode]:
    args = ['--ros-args', '-p', 'mode:=realtime', '-p', 'sim.duration_s:=-1.0',
            '-p', 'sim.wait_for_subscribers:=2']
    return [cls(context=context, cli_args=args, namespace='/cip') for cls in (
        PlantSim, EncoderDriver, StateEstimator, ControllerNode, StepperDriverNode)]


def test_a_second_commander_is_refused_and_the_cart_stops() -> None:
    with ros_context(private_domain_id()) as context:
        rig = _realtime_rig(context)
        plant, stepper, controller = rig[0], rig[4], rig[3]
        assert isinstance(plant, PlantSim) and isinstance(stepper, StepperDriverNode)
        assert isinstance(controller, ControllerNode)
        probe = Probe(context=context)
        executor = EventsExecutor(context=context)
        for node in (*rig, probe):
            executor.add_node(node)
        try:
            assert spin_until(executor, lambda: len(probe.truth) > 1500, 20.0), 'no start'
            foreign = _Foreign(context)
            executor.add_node(foreign)
            started = time.time_ns()
            assert spin_until(executor, lambda: stepper.gate.refusing is not None, 2.0)
            refused_after = (time.time_ns() - started) * 1e-9
            assert spin_until(executor, lambda: stepper.driver.velocity_m_s == 0.0, 1.0)
            foreign.destroy_node()
            spin_for(executor, 0.5)  # one commander again, but no re-arm yet
            still = stepper.driver.velocity_m_s == 0.0 and stepper.gate.refusing is not None
            report = stepper.diagnostics.report() if stepper.diagnostics else None
        finally:
            for node in (*rig, probe):
                node.destroy_node()
    assert refused_after < 0.5, refused_after
    assert still, 'the cart moved again without a re-arm'
    assert report is not None and report.level.name == 'ERROR'
    assert '2 publishers on /cip/command' in report.message
    # The foreign 15 m/s^2 never drove the cart: it never reached the soft limit.
    truth = np.array([v for _, v in sorted(probe.truth.items())])
    assert np.max(np.abs(truth[:, 0])) < 0.45


FLOODER = textwrap.dedent("""
    import sys, time, rclpy
    from std_msgs.msg import Float64
    rclpy.init()
    node = rclpy.create_node('flooder', namespace='/cip')
    pub = node.create_publisher(Float64, 'push', 10)
    end = time.monotonic() + float(sys.argv[1])
    msg, sent = Float64(data=0.0), 0
    while time.monotonic() < end:
        pub.publish(msg)
        sent += 1
        time.sleep(0.0001)
    print(sent, flush=True)
    rclpy.shutdown()
""")


def _window(executor: Any, plant: PlantSim, stepper: StepperDriverNode,
            seconds: float) -> tuple[int, float]:
    """Watchdog stops and the applied share of cycles over ``seconds`` of the loop."""
    stops, before = stepper.watchdog.stops, plant.cycle_statistics()
    spin_for(executor, seconds)
    after = plant.cycle_statistics()
    cycles = after['cycles'] - before['cycles']
    return stepper.watchdog.stops - stops, (after['applied'] - before['applied']) / cycles


def test_a_flood_of_pushes_takes_no_more_than_its_share() -> None:
    """A 10 kHz flood of valid pushes: at most 50 a second are read, the loop runs on.

    Compared with the same loop just before, on the same machine at the same time, the
    flood may not add watchdog stops or take away applied cycles beyond the noise.
    """
    domain = private_domain_id()
    with ros_context(domain) as context:
        rig = _realtime_rig(context)
        plant, stepper = rig[0], rig[4]
        assert isinstance(plant, PlantSim) and isinstance(stepper, StepperDriverNode)
        probe = Probe(context=context)
        executor = EventsExecutor(context=context)
        for node in (*rig, probe):
            executor.add_node(node)
        try:
            assert spin_until(executor, lambda: len(probe.truth) > 2000, 20.0), 'no start'
            quiet = _window(executor, plant, stepper, 3.0)
            start = time.monotonic()
            proc = subprocess.Popen([sys.executable, '-c', FLOODER, '3.5'],
                                    env=ros_env(domain), stdout=subprocess.PIPE, text=True)
            spin_for(executor, 0.3)
            flooded = _window(executor, plant, stepper, 3.0)
            out, _ = proc.communicate(timeout=30)
            spin_for(executor, 0.2)  # the last pushes in flight
            elapsed = time.monotonic() - start
        finally:
            for node in (*rig, probe):
                node.destroy_node()
    truth = np.array([v for _, v in sorted(probe.truth.items())])
    sent, taken, dropped = int(out.split()[-1]), plant.pushes.allowed, plant.pushes.dropped
    # At most 50 a second (plus a burst of 5) are read; every other push that reached the
    # plant (DDS may drop some from its queue first) is dropped unread.
    assert sent > 3000 and dropped > 1000, (sent, dropped)
    assert 0 < taken <= 50 * elapsed + 5 and taken + dropped <= sent, (taken, dropped, sent)
    assert all(n.fault is None for n in rig)
    assert flooded[0] <= quiet[0] + 1, (quiet, flooded)
    assert flooded[1] >= quiet[1] - 0.1, (quiet, flooded)
    assert np.max(np.abs(truth[-1000:, 2])) < 0.05


@pytest.mark.parametrize(('body', 'words'), [
    ('alpha: [0.5\n', ('not valid YAML', 'line 1')),
    ('- 1\n- 2\n', ('must map node names to blocks',)),
    ('/**:\n  ros__parameters: 5\n', ("block '/**' needs a ros__parameters mapping",)),
    (None, ('cannot read parameters file',)),
])
def test_bad_parameter_files_give_one_line(tmp_path: Path, body: str | None,
                                           words: tuple[str, ...]) -> None:
    path = tmp_path / 'params.yaml'
    if body is not None:
        path.write_text(body)
    out = subprocess.run([str(BIN / 'controller'), '--ros-args', '--params-file', str(path)],
                         env=ros_env(private_domain_id()), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 1, out.stderr
    assert 'Traceback' not in out.stderr + out.stdout
    fatal = [line for line in out.stderr.splitlines() if 'FATAL' in line]
    assert len(fatal) == 1 and all(w in fatal[0] for w in words), out.stderr


def test_parameters_no_node_declares_are_named(tmp_path: Path) -> None:
    path = tmp_path / 'typo.yaml'
    path.write_text('/**:\n  ros__parameters:\n    alhpa: 0.3\n'
                    '/cip/controler:\n  ros__parameters:\n    alpha: 0.5\n')
    proc = subprocess.Popen([str(BIN / 'controller'), '--ros-args', '--params-file', str(path),
                             '-p', 'k_sww:=2.0'], env=ros_env(private_domain_id()),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    assert proc.stdout is not None
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not any('k_sww' in x for x in lines):
        lines.append(proc.stdout.readline())
    proc.send_signal(signal.SIGINT)
    out = ''.join(lines) + proc.communicate(timeout=30)[0]
    assert proc.returncode == 0, out
    assert "block '/cip/controler'" in out and 'names no cip_ros node' in out
    assert "'alhpa'" in out and 'did you mean alpha' in out
    assert "'k_sww'" in out and 'did you mean k_sw' in out


@pytest.mark.parametrize(('block', 'shown'), [
    ('/other_ns/controller', "block '/other_ns/controller'"),
    ('controller', "block 'controller (read as /controller)'"),
    ('/cip/*/controller', "block '/cip/*/controller'"),
])
def test_blocks_no_node_of_the_graph_reads_are_named_once(tmp_path: Path, block: str,
                                                          shown: str) -> None:
    """Another namespace, a relative name (rcl reads it from the root), a wrong level."""
    path = tmp_path / 'blocks.yaml'
    path.write_text(f'{block}:\n  ros__parameters:\n    alpha: 0.5\n'
                    '/cip/controller:\n  ros__parameters:\n    k_sw: 2.0\n')
    out = subprocess.run([str(BIN / 'sim_graph'), '--ros-args', '--params-file', str(path),
                          '-p', 'sim.duration_s:=0.2'], env=ros_env(private_domain_id()),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    warned = [line for line in out.stderr.splitlines() if 'names no cip_ros node' in line]
    assert len(warned) == 1 and shown in warned[0], out.stderr[-3000:]
    assert 'alpha = 0.7' in out.stderr  # the block's alpha was not taken


def test_a_recorder_bag_path_that_exists_is_one_line(tmp_path: Path) -> None:
    (tmp_path / 'bag').mkdir()
    out = subprocess.run([str(BIN / 'recorder'), '--ros-args', '-p',
                          f'recorder.bag_path:={tmp_path / "bag"}'],
                         env=ros_env(private_domain_id()), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 1, out.stderr
    assert 'Traceback' not in out.stderr + out.stdout
    fatal = [line for line in out.stderr.splitlines() if 'FATAL' in line]
    assert len(fatal) == 1 and 'exists already' in fatal[0], out.stderr


def test_a_limit_the_present_state_breaks_is_refused_while_armed(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """safety.soft_limit_m below the cart's stopping point, on a balancing lock-step graph.

    The controller and the stepper driver refuse it with the value, the state and the
    limit; a limit the state keeps is taken; the pendulum stays up.
    """
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    nodes: list[Node] = []
    results: dict[str, list[Any]] = {}

    def change(probe: Probe, n: int, u: float) -> None:
        if n != 300:
            return
        for node in (nodes[3], nodes[4]):  # controller, stepper driver
            tight = node.set_parameters([Parameter('safety.soft_limit_m', value=0.001)])[0]
            loose = node.set_parameters([Parameter('safety.soft_limit_m', value=0.44)])[0]
            results[node.get_name()] = [tight, loose,
                                        node.get_parameter('safety.soft_limit_m').value]

    code = spin_nodes(compose(GraphArguments(), [lambda: Probe(on_command=change)], nodes),
                      ['--ros-args', '-p', 'sim.wait_for_subscribers:=2',
                       '-p', 'sim.duration_s:=2.0'], until=plant_finished)
    assert code == 0
    assert set(results) == {'controller', 'stepper_driver'}
    for name, (tight, loose, value) in results.items():
        assert not tight.successful, name
        assert 'refused while' in tight.reason and 'armed' in tight.reason, tight.reason
        assert 'x = ' in tight.reason and 'safety.soft_limit_m = +-0.001 m' in tight.reason
        assert loose.successful, (name, loose.reason)
        assert value == 0.44
    probe = nodes[5]
    assert isinstance(probe, Probe)
    _, truth, _ = probe.arrays()
    assert len(truth) == 2001 and np.max(np.abs(truth[-300:, 2])) < 0.1


def _recorded_run(tmp_path: Path, gaps: list[float]) -> tuple[subprocess.CompletedProcess[str],
                                                               Path]:
    bag = tmp_path / 'bag'
    proc = subprocess.Popen(
        [str(BIN / 'sim_graph'), '--record', '--ros-args', '-p', 'mode:=realtime',
         '-p', 'sim.duration_s:=20.0', '-p', f'recorder.bag_path:={bag}'],
        env=ros_env(private_domain_id()), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 60.0
    out = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        out.append(line)
        if 'armed on the first state estimate' in line:
            break
    time.sleep(1.0)
    for gap in gaps:
        proc.send_signal(signal.SIGINT)
        time.sleep(gap)
    rest, _ = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, ''.join(out) + rest), bag


def test_a_signal_stops_cleanly_and_keeps_the_bag(tmp_path: Path) -> None:
    """One signal (a second one ends the process at once: test_stops.py)."""
    from cip_ros.analysis import load_run
    result, bag = _recorded_run(tmp_path, [0.0])
    assert result.returncode == 0, result.stdout[-3000:]
    assert 'FATAL' not in result.stdout and 'Traceback' not in result.stdout
    assert (bag / 'metadata.yaml').is_file()
    assert load_run(bag).series('ground_truth/state').count > 100


HANGING_EXECUTABLE = textwrap.dedent("""
    import sys, time
    from rclpy.node import Node
    import cip_ros.ros.spin as spin

    spin.SHUTDOWN_LIMIT_S = 1.0

    class Hangs(Node):
        def __init__(self):
            super().__init__('hangs')
            self.create_timer(0.05, lambda: print('spinning', flush=True))

        def destroy_node(self):
            print('destroying', flush=True)
            time.sleep(3600)  # as a participant that deadlocks in Fast DDS

    sys.exit(spin.spin_nodes([Hangs], ['hangs'], fresh_process=True))
""")


def test_an_executable_whose_nodes_hang_while_destroyed_ends_after_the_limit() -> None:
    """A stop request, then a destroy_node that never returns: exit 1 with the tracebacks.

    Without the limit the process would need SIGKILL (SIGINT and SIGTERM only ask).
    """
    proc = subprocess.Popen([sys.executable, '-c', HANGING_EXECUTABLE],
                            env=ros_env(private_domain_id()), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and proc.stdout.readline().strip() != 'spinning':
        pass
    proc.send_signal(signal.SIGINT)
    start = time.monotonic()
    try:
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    elapsed = time.monotonic() - start
    assert proc.returncode == 1, err[-2000:]
    assert 'destroying' in out
    assert 1.0 <= elapsed < 20.0
    assert 'Timeout (0:00:01)!' in err and 'in destroy_node' in err, err[-2000:]


def test_experiment_runs_with_options_only_and_names_an_unknown_experiment() -> None:
    """No experiment named is the default (table2), with or without options; a typo is named.

    Python 3.11's argparse refuses a left-out '*' positional that has choices.
    """
    from cip_ros.tools.experiment import main
    with pytest.raises(SystemExit) as caught:
        main(['tabel2'])
    assert caught.value.code == 2
    out = subprocess.run([str(BIN / 'experiment'), '--out', '/nonexistent/never_written',
                          '--duration', '0'], capture_output=True, text=True, timeout=60,
                         env=ros_env(private_domain_id()))
    assert out.returncode == 2 and 'invalid choice' not in out.stderr, out.stderr
    assert '--duration' in out.stderr
    out = subprocess.run([str(BIN / 'experiment'), 'tabel2'], capture_output=True, text=True,
                         timeout=60, env=ros_env(private_domain_id()))
    assert out.returncode == 2 and "invalid choice: 'tabel2'" in out.stderr, out.stderr


@pytest.mark.parametrize('value', ['-5', 'nan', 'inf', '1e12', '0'])
def test_offline_durations_are_checked_before_running(value: str) -> None:
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.simulate', '--duration', value],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and 'Traceback' not in out.stderr
    assert '--duration' in out.stderr and value.lstrip('-') in out.stderr.lower()
    out = subprocess.run([str(BIN / 'experiment'), 'table2', '--duration', value, '--out',
                          '/nonexistent/never_written'], capture_output=True, text=True,
                         timeout=60, env=ros_env(private_domain_id()))
    assert out.returncode == 2 and '--duration' in out.stderr, out.stderr
    assert not Path('/nonexistent/never_written').exists()
