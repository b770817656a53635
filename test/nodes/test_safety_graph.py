"""Fail-safe behaviour of the nodes and of the running graph.

In-process tiers first (the composed graph on one executor: bad messages leave a
lock-step run bit-identical to the offline runner, a fall trips the controller and
the stalled plant ends the run, the stepper's watchdog and rail limits on a real-time
rig, runtime parameter validation of every node), then fault tests on real processes
in real time: the estimator, the controller or the stepper driver killed mid-run, a
push past the fall threshold, disarm and re-arm, NaN and malformed messages, runtime
parameter rejections, bad parameter files, and the bag recorded through the faults.

Stop-time bound: from the last command to a standing cart takes at most
``stop_time_bound_s`` = safety.command_timeout_s + v_max / a_max + 0.1 s of margin (the
watchdog's 5 ms look-up period and scheduling) = 0.02 + 0.05 + 0.1 = 0.17 s with the
defaults. The real-time sessions run the loop at 500 Hz (``RATE_HZ``); the safety
settings are in seconds, so the bound is the same. The kill tests hold the stop to it
in the simulation's time: the wall-clock stop less the longest pause of the plant's
process, which also runs the stepper driver (the simulated cart stands still in such
a pause). Pauses are printed; one of 1.0 s right after a kill was seen.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import contextlib
import dataclasses
import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from graph_tools import (
    accel_cdr,
    call,
    fastdds_shm_clean,
    fastdds_transports,
    FaultProbe,
    joints_cdr,
    LOCAL_DISCOVERY,
    note_retry,
    private_domain_id,
    Probe,
    ros_context,
    ros_env,
    spin_for,
    spin_until,
    start,
    start_composed,
    stop_all,
    stop_time_s,
    thread_names,
)
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.serialization import deserialize_message, serialize_message
from rig_tools import realtime_parameters
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import Trigger

from cip_ros.core.config import ALL_SPECS, Config, StepperConfig
from cip_ros.core.environ import set_for
from cip_ros.core.health import Health, HealthReport
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.safety import ArmState, stop_time_bound_s
from cip_ros.core.scenarios import Scenario
from cip_ros.graph import wire
from cip_ros.graph.description import describe, GraphArguments, ros_arguments
from cip_ros.nodes.controller import ControllerNode
from cip_ros.nodes.encoder_driver import EncoderDriver
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.nodes.sim_graph import compose, plant_finished
from cip_ros.nodes.state_estimator import StateEstimator
from cip_ros.nodes.stepper_driver import StepperDriverNode
from cip_ros.ros import conversions as conv
from cip_ros.ros.qos import LATCHED_QOS, LOOP_PUBLISHER_QOS
from cip_ros.ros.spin import spin_nodes

COMMAND_TIMEOUT_S = ALL_SPECS['safety.command_timeout_s'].default
STOP_BOUND_S = stop_time_bound_s(COMMAND_TIMEOUT_S, StepperConfig().max_velocity_m_s,
                                 StepperConfig().max_acceleration_m_s2)
"""Worst-case stop time with the default timeout and stepper limits (s): 0.17 s."""
NODES = ('/cip/plant_sim', '/cip/encoder_driver', '/cip/state_estimator', '/cip/controller',
         '/cip/stepper_driver')
COMMON_KEYS = ('loop_rate_hz', 'latency_median_ms', 'latency_max_ms', 'rejected_messages',
               'dropped_samples')


@pytest.fixture(autouse=True, scope='module')
def _local_discovery() -> Iterator[None]:
    """DDS discovery on this host only, for the test process and the graphs it starts."""
    with set_for(LOCAL_DISCOVERY):
        yield


def _stamp(ns: int) -> Time:
    return conv.ns_to_stamp(ns)


# Messages ------------------------------------------------------------------------------

def test_health_reports_round_trip_through_a_diagnostic_array() -> None:
    report = HealthReport('/cip/controller', Health.ERROR, 'tripped: fell', 'cip_ros',
                          (('armed', 'false'), ('trips', '1')))
    msg = deserialize_message(wire.diagnostic_array_cdr(5, [report]), DiagnosticArray)
    assert isinstance(msg, DiagnosticArray) and msg.status[0].level == b'\x02'
    assert conv.msg_to_health(msg) == [report]
    assert report.value('trips') == '1'
    msg.status[0].level = b'\x07'
    with pytest.raises(ValueError, match='level 7 is not one of'):
        conv.msg_to_health(msg)
    with pytest.raises(ValueError, match='push nan rad/s is not finite'):
        conv.msg_to_push(Float64(data=math.nan))


# In-process: the composed graph ------------------------------------------------------

def _run(monkeypatch: pytest.MonkeyPatch, ros_args: list[str],
         on_command: Callable[[Probe, int, float], None] | None = None,
         ) -> tuple[Probe, list[Node], list[HealthReport], int]:
    """Lock-step composed graph plus a probe and a /diagnostics listener."""
    monkeypatch.setenv('ROS_DOMAIN_ID', str(private_domain_id()))
    nodes: list[Node] = []
    reports: list[HealthReport] = []

    def listener() -> Node:
        node = Node('diagnostics_listener', namespace='/cip')
        node.create_subscription(DiagnosticArray, '/diagnostics',
                                 lambda m: reports.extend(conv.msg_to_health(m)), 100)
        return node

    factories = compose(GraphArguments(), [lambda: Probe(on_command=on_command), listener],
                        nodes)
    code = spin_nodes(factories, ['--ros-args', '-p', 'sim.wait_for_subscribers:=2',
                                  '-p', 'diagnostics_period_s:=0.1', *ros_args],
                      until=plant_finished)
    probe = nodes[5]
    assert isinstance(probe, Probe)
    return probe, nodes[:5], reports, code


def _node_of(report: HealthReport) -> str:
    """The full name of the node that made a /diagnostics status."""
    return dict(report.values)['node']


def _node(nodes: list[Node], cls: type[Any]) -> Any:
    return next(n for n in nodes if isinstance(n, cls))


def test_malformed_messages_leave_the_lockstep_run_bit_identical(
        monkeypatch: pytest.MonkeyPatch, stabilization: Scenario) -> None:
    nodes: list[Node] = []
    rounds = (300, 600, 900)
    counts_names, joint_names = ['cart_encoder', 'pendulum_encoder'], ['cart', 'pendulum']

    def inject(probe: Probe, n: int, u: float) -> None:
        if n not in rounds:
            return
        # Delivered as the executor would deliver them, between two samples.
        stamp = max(probe.commands) + 1  # not a sample stamp
        old = 1  # older than every sample since the first
        encoder = _node(nodes, EncoderDriver)
        for m in (joints_cdr(counts_names, [math.nan, 0.0], stamp_ns=stamp),
                  joints_cdr(['a', 'b'], [1.0, 2.0], stamp_ns=stamp),
                  joints_cdr(counts_names, [1.0], stamp_ns=stamp),
                  joints_cdr(counts_names, [1.5, 2.0], stamp_ns=stamp),
                  joints_cdr(counts_names, [1.0, 2.0], stamp_ns=old)):
            encoder.source._on_data(m)
        estimator = _node(nodes, StateEstimator)
        for m in (joints_cdr(joint_names, [math.nan, 0.0], stamp_ns=stamp),
                  joints_cdr(joint_names[::-1], [0.0, 0.0], stamp_ns=stamp),
                  joints_cdr(joint_names, [0.0], stamp_ns=stamp),
                  joints_cdr(joint_names, [0.0, 0.0], stamp_ns=old)):
            estimator._on_positions(m)
        for a in (accel_cdr(math.nan, stamp), accel_cdr(math.inf, stamp), accel_cdr(0.0, old)):
            estimator._on_applied(a)
        controller = _node(nodes, ControllerNode)
        for m in (joints_cdr(joint_names, [0.0, 0.0], [math.nan, 0.0], stamp_ns=stamp),
                  joints_cdr(joint_names, [math.inf, 0.0], [0.0, 0.0], stamp_ns=stamp),
                  joints_cdr(['x', 'y'], [0.0, 0.0], [0.0, 0.0], stamp_ns=stamp),
                  joints_cdr(joint_names, [0.0, 0.0], stamp_ns=stamp),
                  joints_cdr(joint_names, [0.0, 0.0], [0.0, 0.0], stamp_ns=old)):
            controller._on_state(m)
        stepper = _node(nodes, StepperDriverNode)
        for a in (accel_cdr(math.nan, stamp), accel_cdr(-math.inf, stamp), accel_cdr(1.0, old)):
            stepper._on_command(a)
        plant = _node(nodes, PlantSim)
        for m in (joints_cdr(['cart_stepper'], [0.0], [math.nan], stamp_ns=stamp),
                  joints_cdr(['cart_stepper'], [0.5], [0.0], stamp_ns=stamp),
                  joints_cdr(['wheel'], [0.0], [0.0], stamp_ns=stamp)):
            plant._on_command(m)
        plant._on_push(serialize_message(Float64(data=math.nan)))

    monkeypatch.setenv('ROS_DOMAIN_ID', str(private_domain_id()))
    reports: list[HealthReport] = []
    factories = compose(GraphArguments(), [lambda: Probe(on_command=inject)], nodes)
    code = spin_nodes(factories, ['--ros-args', '-p', 'sim.wait_for_subscribers:=2',
                                  '-p', 'sim.duration_s:=1.5', '-p', 'diagnostics_period_s:=0.1'],
                      until=plant_finished)
    assert code == 0
    probe = nodes[5]
    assert isinstance(probe, Probe)
    _, truth, commands = probe.arrays()
    ref = run_closed_loop(Config(), stabilization, duration_s=1.5)
    # Sample by sample, to the last bit: not one bad message changed a command, and no
    # command went out for one (the probe keys commands by stamp).
    np.testing.assert_array_equal(truth, ref.true_state)
    np.testing.assert_array_equal(commands, ref.command_m_s2)
    assert sorted(probe.commands) == sorted(probe.truth)
    expected = {EncoderDriver: 5, StateEstimator: 7, ControllerNode: 5, StepperDriverNode: 3,
                PlantSim: 4}
    for cls, per_round in expected.items():
        node = _node(nodes, cls)
        assert node.log.rejected == per_round * len(rounds), cls
        reports.append(node.diagnostics.report())
        assert reports[-1].value('rejected_messages') == str(per_round * len(rounds))


def test_every_node_reports_on_diagnostics(monkeypatch: pytest.MonkeyPatch) -> None:
    _, nodes, reports, code = _run(monkeypatch, ['-p', 'sim.duration_s:=2.0'])
    assert code == 0
    names = {_node_of(r) for r in reports}
    assert set(NODES) <= names, names
    for name in NODES:
        last = [r for r in reports if _node_of(r) == name][-1]
        for key in COMMON_KEYS:
            last.value(key)  # present
        # diagnostic_updater's naming: '<node>: <task>', and a hardware id.
        assert last.name.startswith(f'{name.rsplit("/", 1)[-1]}: ')
        assert last.hardware_id == ('simulation' if name == '/cip/plant_sim' else 'none')
    controller = [r for r in reports if _node_of(r) == '/cip/controller'][-1]
    assert controller.value('armed') == 'true' and controller.level is Health.OK
    assert controller.value('state') == 'armed'
    stepper = [r for r in reports if _node_of(r) == '/cip/stepper_driver'][-1]
    assert stepper.value('watchdog') == 'off (lockstep)'
    assert stepper.value('position_referenced') == 'true'
    plant = [r for r in reports if _node_of(r) == '/cip/plant_sim'][-1]
    for key in ('missed_samples', 'end_stop_hits', 'stalled'):
        plant.value(key)
    # Lock-step: latency is not meaningful in simulated time.
    assert controller.value('latency_median_ms') == 'n/a'
    rates = [float(r.value('loop_rate_hz')) for r in reports
             if _node_of(r) == '/cip/controller']
    assert max(rates) > 500.0  # samples per second of wall time, lock-step


def test_lockstep_fall_trips_the_controller_and_the_stalled_plant_ends_the_run(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def push(probe: Probe, n: int, u: float) -> None:
        if n == 500:
            probe.create_publisher(Float64, 'push', 10).publish(Float64(data=10.0))

    probe, nodes, reports, code = _run(monkeypatch, ['-p', 'sim.duration_s:=5.0',
                                                     '-p', 'safety.stall_timeout_s:=0.3'], push)
    assert code == 2  # a stalled run fails sim_graph (and experiment) too
    plant, controller = _node(nodes, PlantSim), _node(nodes, ControllerNode)
    assert plant.finished.result() is False and plant.session.stalled
    assert plant.rig.plant.sample < 5000
    supervisor = controller.supervisor
    assert supervisor.state is ArmState.TRIPPED and supervisor.trips == 1
    assert 'pendulum fell: |theta| =' in supervisor.reason
    # No command after the trip: the last one is for the sample before the plant stopped.
    assert max(probe.commands) < plant.rig.plant.sample * plant.session.dt_ns
    ok, why = supervisor.arm(controller._last_state, 0.0)
    assert not ok and 'safety.arm_angle_rad' in why
    trip = [r for r in reports if _node_of(r) == '/cip/controller' and r.level is Health.ERROR]
    assert trip and trip[0].value('state') == 'tripped'
    assert any(_node_of(r) == '/cip/plant_sim' and r.value('stalled') == 'true'
               for r in reports)


def test_the_plant_exits_nonzero_when_the_lockstep_loop_stalls(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # plant_sim alone, with a stepper that answers only the first 100 samples.
    monkeypatch.setenv('ROS_DOMAIN_ID', str(private_domain_id()))
    answered: list[int] = []

    class Echo(Node):
        def __init__(self) -> None:
            super().__init__('echo', namespace='/cip')
            self.pub = self.create_publisher(JointState, 'stepper/command', 10)
            self.create_subscription(JointState, 'encoder/counts', self._on_counts, 10)

        def _on_counts(self, msg: JointState) -> None:
            if len(answered) < 100:
                answered.append(1)
                self.pub.publish(joints_cdr(['cart_stepper'], [0.0], [0.0],
                                         conv.stamp_to_ns(msg.header.stamp)))

    code = spin_nodes([PlantSim, Echo], ['--ros-args', '-p', 'safety.stall_timeout_s:=0.2'],
                      until=lambda nodes: nodes[0].finished)  # type: ignore[attr-defined]
    assert code == 2
    assert len(answered) == 100


class Commander(Node):
    """Stands in for an armed controller: answers each position sample with a command.

    ``burst(accel, n)`` answers n samples and stops by itself; ``hold(accel)`` answers
    until ``stop()``. ``last_stamp_ns`` is the stamp of the last command sent.
    """

    def __init__(self, context: Context) -> None:
        super().__init__('commander', namespace='/cip', context=context)
        self.accel = 0.0
        self.left = 0
        self.last_stamp_ns = 0
        self.pub = self.create_publisher(AccelStamped, 'command', 10)
        armed = self.create_publisher(Bool, 'controller/armed', LATCHED_QOS)
        armed.publish(Bool(data=True))
        self.create_subscription(JointState, 'joint_states', self._on_sample, 10)

    def burst(self, accel: float, n: int) -> None:
        self.accel, self.left = accel, n

    def hold(self, accel: float) -> None:
        self.accel, self.left = accel, -1

    def stop(self) -> None:
        self.left = 0

    @property
    def done(self) -> bool:
        return self.left == 0

    def _on_sample(self, msg: JointState) -> None:
        if self.left != 0:
            self.last_stamp_ns = conv.stamp_to_ns(msg.header.stamp)
            self.pub.publish(accel_cdr(self.accel, self.last_stamp_ns))
            self.left -= 1 if self.left > 0 else 0


def test_stepper_watchdog_and_rail_limits_on_a_realtime_rig() -> None:
    domain = private_domain_id()
    with ros_context(domain) as context:
        args = ['--ros-args', '-p', 'mode:=realtime', '-p', 'sim.duration_s:=-1.0']
        rclpy_args = dict(context=context, cli_args=args, namespace='/cip')
        # The commander's commands answer no sample of the plant: start at once.
        plant = PlantSim(**rclpy_args, parameter_overrides=[
            Parameter('sim.hold_until_reply', value=False)])
        encoder = EncoderDriver(**rclpy_args)
        stepper = StepperDriverNode(**rclpy_args)
        commander = Commander(context)
        probe = FaultProbe(context)
        executor = EventsExecutor(context=context)
        nodes: list[Node] = [plant, encoder, stepper, commander, probe]
        for node in nodes:
            executor.add_node(node)
        try:
            assert spin_until(executor, lambda: len(probe.truth) > 50
                              and stepper.drive.referenced, 20.0), 'rig did not start'
            # 1. Full speed (1 m/s after 50 ms at 20 m/s^2), then silence: the watchdog
            # ramps to a stop at a_max.
            commander.burst(20.0, 70)
            assert spin_until(executor, lambda: commander.done, 2.0)
            last = commander.last_stamp_ns
            assert spin_until(executor, lambda: stepper.watchdog.state == 'stopped', 2.0)
            spin_for(executor, 0.05)
            ramp_stop = stop_time_s(probe.truth_array(), last)
            ramp = probe.truth_array()
            ramp = ramp[ramp[:, 0] >= last]
            assert stepper.watchdog.stops == 1 and stepper.drive.braked_samples == 0
            # 2. Flat out towards the rail's end: braked inside the soft limit, held there.
            commander.hold(-20.0)
            assert spin_until(executor, lambda: stepper.drive.braked_samples > 0, 3.0)
            spin_for(executor, 0.5)
            held = probe.truth_array()[-300:]
            report = stepper.diagnostics.report()
            # 3. Inward commands are followed again.
            commander.hold(5.0)
            spin_for(executor, 0.1)
            commander.stop()
            spin_for(executor, 0.05)
        finally:
            for node in nodes:
                node.destroy_node()
    truth = probe.truth_array()
    # Stop time from the last command: the timeout, then 1 m/s at 20 m/s^2 = 0.05 s.
    assert ramp[0, 2] == 1.0
    assert COMMAND_TIMEOUT_S + 0.05 - 0.003 <= ramp_stop <= STOP_BOUND_S, ramp_stop
    print(f'commands stopped at 1 m/s: cart stopped {ramp_stop * 1e3:.1f} ms later '
          f'(bound {STOP_BOUND_S * 1e3:.0f} ms)')
    # The cart never passed the soft limit (nor, so, the end stop); microstep rounding aside.
    assert truth[:, 1].min() >= -0.45 - 1e-6
    assert plant.rig.end_stop_hits == 0
    assert np.all(held[:, 2] == 0.0) and np.all(held[:, 1] > -0.45 - 1e-6)
    assert held[-1, 1] < -0.44  # it got there
    assert int(report.value('rail_brake_samples')) > 0
    assert report.value('watchdog') == 'ok'
    # The stepper's own limits held throughout: never above 1 m/s, and flagged.
    assert np.max(np.abs(truth[:, 2])) <= 1.0
    assert int(report.value('limited_samples')) > 0
    assert truth[-1, 1] > held[-1, 1]  # moved back inwards


def test_runtime_changes_are_validated_by_every_node(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv('ROS_DOMAIN_ID', str(private_domain_id()))
    rclpy.init()
    try:
        nodes = {cls: cls() for cls in (PlantSim, EncoderDriver, StateEstimator,
                                        ControllerNode, StepperDriverNode)}
        cases: list[tuple[type[Any], str, Any, tuple[str, ...]]] = [
            (ControllerNode, 'safety.fall_angle_rad', 0.0, ('fall_angle_rad', '0.0', '0')),
            (ControllerNode, 'safety.arm_angle_rad', 0.6,
             ('safety.arm_angle_rad = 0.6 must be < safety.fall_angle_rad = 0.5',)),
            (ControllerNode, 'q_diag', [0.1, 0.1], ('q_diag', '2 entries', 'exactly 5')),
            (ControllerNode, 'q_diag', [0.1, -1.0, 0.1, 0.1, 0.1],
             ('q_diag[1] = -1.0 must be >= 0',)),
            (ControllerNode, 'r', 0.0, ('r', '0.0', '1e-06')),
            (ControllerNode, 'model.half_length_m', -0.3,
             ('model.half_length_m', '-0.3', '0.0')),
            (ControllerNode, 'sample_rate_hz', 500.0, ('read-only', 'sample_rate_hz')),
            (StepperDriverNode, 'safety.command_timeout_s', 0.0,
             ('command_timeout_s', '0.0', '0.001')),
            (StepperDriverNode, 'safety.soft_limit_m', -0.1, ('soft_limit_m', '-0.1', '0')),
            (StepperDriverNode, 'stepper.max_acceleration_m_s2', 10.0, ('read-only',)),
            (StateEstimator, 'estimator.cart_accel_noise_m_s2', 0.0,
             ('cart_accel_noise_m_s2', '0.0', '1e-06')),
            (StateEstimator, 'safety.max_input_age_s', 100.0,
             ('max_input_age_s', '100.0', '10')),
            (EncoderDriver, 'encoder.cart_counts_per_m', 1.0, ('read-only',)),
            (PlantSim, 'mode', 'realtime', ('read-only',)),
        ]
        for cls, name, value, words in cases:
            node = nodes[cls]
            before = node.get_parameter(name).value
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful, (name, value)
            assert all(w in result.reason for w in words), result.reason
            assert node.get_parameter(name).value == before
        # Valid safety changes take effect at once.
        controller = nodes[ControllerNode]
        assert controller.set_parameters([Parameter('safety.fall_angle_rad',
                                                    value=0.4)])[0].successful
        assert controller.supervisor.limits.fall_angle_rad == 0.4
        stepper = nodes[StepperDriverNode]
        assert stepper.set_parameters([Parameter('safety.soft_limit_m',
                                                 value=0.3)])[0].successful
        assert stepper.drive.rail.soft_limit_m == 0.3
        for node in nodes.values():
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


# Real processes in real time ---------------------------------------------------------

LOOP_NODES = ('plant_sim', 'encoder_driver', 'state_estimator', 'controller', 'stepper_driver')
RATE_HZ = float(os.environ.get('CIP_FAULT_RATE_HZ', '500.0'))
"""Loop rate of the real-time fault tests (Hz). Half the paper's 1 kHz: on two shared cores
a 1 ms period is shorter than the processes' round trip (~1.2 ms median), so most
commands would come a sample late; the safety behaviour under test is set in seconds."""
BALANCED_RAD = 0.1
"""|theta| within which the pendulum counts as balanced (the arming limit is 0.2 rad)."""


@dataclasses.dataclass
class Session:
    """What a fault session on the running graph observed."""

    probe: FaultProbe
    logs: dict[str, str]
    events: dict[str, Any]
    codes: dict[str, int | None]


Graph = tuple[FaultProbe, EventsExecutor, dict[str, subprocess.Popen[bytes]], dict[str, str]]


@contextlib.contextmanager
def running_graph(tmp: Path, separate: tuple[str, ...], *,
                  record: Path | None = None) -> Iterator[Graph]:
    """The loop in real time, ``separate`` nodes in processes of their own (to be killed).

    The others are composed in one 'rig' process; a recorder runs when ``record``. Few
    processes on two cores: each process boundary adds latency and CPU. The plant
    starts when the probe opens its gate, once every loop topic has its publisher and
    subscribers and the arm service answers. Discovery is pairwise, so the estimator may
    still meet the controller's subscription a little later than the probe does; if
    the controller then arms too late (no command while the pendulum is within the
    arming angle), or the plant never starts, the start is repeated once with fresh
    processes.
    """
    for attempt in (1, 2):
        yielded = False
        try:
            with _start_graph(tmp / f'attempt{attempt}', separate, record) as graph:
                probe = graph[0]
                _require(spin_until(graph[1], lambda p=probe: len(p.commands) > 0, 1.0),
                         'the controller never armed')
                yielded = True
                yield graph
                return
        except PreconditionError as err:
            if yielded or attempt == 2:
                raise
            note_retry(f'the graph did not start ({str(err).splitlines()[0]})')


@contextlib.contextmanager
def _start_graph(tmp: Path, separate: tuple[str, ...], record: Path | None) -> Iterator[Graph]:
    tmp.mkdir(parents=True, exist_ok=True)
    domain = private_domain_id()
    subscribers = 3 if record is not None else 2  # encoder driver, probe, recorder
    if record is not None and record.exists():
        shutil.rmtree(record)
    # The graph as the launch file describes it, in real time, one rig process with the
    # nodes not in ``separate``, and a process of its own for each of those.
    graph = GraphArguments(mode='realtime', record=record is not None,
                           bag_path=str(record or ''),
                           extra={**realtime_parameters(), 'sample_rate_hz': RATE_HZ,
                                  'sim.duration_s': -1.0,
                                  'recorder.storage': 'mcap'})
    described = {n.name: n for n in describe(graph)}
    rig = [name for name in LOOP_NODES if name not in separate]
    rig_args = ros_arguments(described['plant_sim'], graph)
    rig_args += ['-p', f'sim.wait_for_subscribers:={subscribers}']
    procs = {'rig': start_composed(rig, rig_args, domain, tmp / 'rig.log')}
    for name in [*separate, *(['recorder'] if record is not None else [])]:
        procs[name] = start(name, ros_arguments(described[name], graph), domain,
                            tmp / f'{name}.log')
    logs: dict[str, str] = {}
    try:
        with ros_context(domain) as context:
            probe = FaultProbe(context)
            executor = EventsExecutor(context=context)
            executor.add_node(probe)
            try:
                assert spin_until(executor, probe.loop_connected, 30.0), 'graph never connected'
                probe.open_gate()
                # A start on a loaded machine can be slow enough for the controller's
                # stale-state watchdog to trip while the plant holds the pendulum (its
                # held samples come at 10 Hz): a start-up failure, tried once more.
                _require(spin_until(executor, lambda: len(probe.truth) > 0, 20.0),
                         'the plant never started')
                probe.close_gate()
                yield probe, executor, procs, logs
            finally:
                probe.destroy_node()
    except AssertionError as err:
        stop_all(list(procs.values()))
        raise type(err)(f'{err}\n{_log_tails(tmp)}') from err
    finally:
        stop_all(list(procs.values()))
        logs.update({p.stem: p.read_text(errors='replace') for p in tmp.glob('*.log')})
        fastdds_shm_clean()


def _log_tails(tmp: Path) -> str:
    """The warnings and errors of a session's processes (the rate reports left out)."""
    lines = []
    for path in sorted(tmp.glob('*.log')):
        keep = [x for x in path.read_text(errors='replace').splitlines()
                if ('WARN' in x or 'ERROR' in x or 'FATAL' in x) and 'missed' not in x]
        lines += [f'--- {path.stem}', *keep[:15]]
    return '\n'.join(lines)


def _window(probe: FaultProbe, seconds: float) -> np.ndarray:
    truth = probe.truth_array()
    return truth[truth[:, 0] >= truth[-1, 0] - seconds * 1e9]


def _balanced(probe: FaultProbe, seconds: float) -> bool:
    return bool(np.max(np.abs(_window(probe, seconds)[:, 3])) < BALANCED_RAD)


class PreconditionError(AssertionError):
    """The graph did not start: the plant never ran, or the controller never armed.

    Start-up on two shared cores is not the behaviour under test, so ``running_graph``
    starts such a graph once more, and the retry is counted and reported at the end of
    the run (test/conftest.py). A graph that starts but cannot balance is a failure.
    """


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise PreconditionError(what)


def _wait_balanced(probe: FaultProbe, executor: EventsExecutor) -> None:
    started = probe.truth[0][0]
    ok = spin_until(executor, lambda: probe.truth[-1][0] - started > 2.0e9
                    and _balanced(probe, 0.5), 15.0)
    assert ok, (f'did not balance before the fault; theta = {probe.truth[-1][3]:.3f} rad; '
                f'{_trace(probe)}')


def _trace(probe: FaultProbe) -> str:
    """Max |theta| per 0.5 s, for assertion messages."""
    truth = probe.truth_array()
    t = (truth[:, 0] - truth[0, 0]) * 1e-9
    parts = []
    for a in np.arange(0.0, t[-1], 0.5):
        theta = truth[(t >= a) & (t < a + 0.5), 3]
        parts.append(f'{a:.1f}:{np.max(np.abs(theta)):.3f}' if len(theta) else f'{a:.1f}:-')
    return ' '.join(parts)


@pytest.fixture(scope='module')
def faults_session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    """Balance; reject three parameter changes; kill the controller."""
    return _faults(tmp_path_factory.mktemp('faults'))


def _faults(tmp: Path) -> Session:
    bag = tmp / 'bag'
    events: dict[str, Any] = {'bag': bag}
    with running_graph(tmp, ('controller',), record=bag) as (probe, executor, procs, logs):
        _wait_balanced(probe, executor)
        events['threads'] = {name: thread_names(p.pid) for name, p in procs.items()}
        # Three invalid runtime changes, one at a time.
        client = AsyncParameterClient(probe, '/cip/controller')
        assert client.wait_for_services(timeout_sec=10.0)
        results = []
        for name, value in (('alpha', 1.5), ('alpha', -0.1), ('k_sw', 0.0)):
            results.append((name, value, call(executor, client.set_parameters(
                [Parameter(name, value=value)])).results[0]))
            spin_for(executor, 0.2)
        events['parameter_results'] = results
        events['parameters_after'] = [v.double_value for v in call(
            executor, client.get_parameters(['alpha', 'k_sw'])).values]
        spin_for(executor, 0.5)
        events['balanced_after_parameters'] = _balanced(probe, 1.1)
        # Kill the controller.
        events['kill_ns'] = time.time_ns()
        procs['controller'].send_signal(signal.SIGKILL)
        _settle_after_kill(probe, executor)
        # Reports whose whole period is after the kill: one received 2.1 s after it was
        # made at least 1 s after it unless delivered more than 1.1 s late.
        since = events['kill_ns'] + int(2.1e9)
        assert spin_until(executor, lambda: probe.report('/cip/plant_sim', since) is not None
                          and probe.report('/cip/stepper_driver', since) is not None, 5.0)
        events['reports_after_kill'] = {n: probe.report(n, since) for n in NODES}
        # The recorder closes its bag on SIGINT.
        procs['recorder'].send_signal(signal.SIGINT)
        procs['recorder'].wait(20)
        events['trace'] = _trace(probe)
    codes = {name: p.returncode for name, p in procs.items()}
    return Session(probe, logs, events, codes)


CONSUMED = {'encoder/counts': ('/cip/encoder_driver',),
            'joint_states': ('/cip/state_estimator', '/cip/stepper_driver'),
            'state_estimate': ('/cip/controller',),
            'stepper/command': ('/cip/plant_sim',),
            'stepper/applied_acceleration': ('/cip/state_estimator',)}
"""The loop topics the intruder publishes on, and the nodes that consume each."""


@pytest.fixture(scope='module')
def intruders_session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    """Balance, then intruders: NaN and malformed messages on every topic the loop consumes.

    A second publisher on each of them; the loop stops.
    """
    tmp = tmp_path_factory.mktemp('intruders')
    events: dict[str, Any] = {}
    with running_graph(tmp, ('controller',)) as (probe, executor, procs, logs):
        _wait_balanced(probe, executor)
        pubs = {t: probe.create_publisher(AccelStamped if t.endswith('acceleration')
                                          else JointState, t, LOOP_PUBLISHER_QOS)
                for t in CONSUMED}
        probe.watch_outputs(True)
        assert spin_until(executor, lambda: probe.outputs_matched() and all(
            p.get_subscription_count() >= 1 for p in pubs.values()), 5.0)
        injected: list[int] = []
        enc, jn = ['cart_encoder', 'pendulum_encoder'], ['cart', 'pendulum']
        events['start_ns'] = time.time_ns()
        for _ in range(10):
            s = time.time_ns() - 200_000  # fresh; no real sample carries it
            injected.append(s)
            pubs['encoder/counts'].publish(joints_cdr(enc, [math.nan, 1.0], stamp_ns=s))
            pubs['joint_states'].publish(joints_cdr(jn, [0.0], stamp_ns=s))
            pubs['state_estimate'].publish(joints_cdr(jn, [0.0, math.nan], [0.0, 0.0], s))
            pubs['stepper/command'].publish(joints_cdr(['wheel'], [0.0], [0.0], s))
            pubs['stepper/applied_acceleration'].publish(accel_cdr(math.nan, s))
            spin_for(executor, 0.03)
        consumers = {n for names in CONSUMED.values() for n in names}

        def reported() -> bool:
            return all((r := probe.report(n, events['start_ns'])) is not None
                       and r.level is Health.ERROR for n in consumers)
        events['reported'] = spin_until(executor, reported, 5.0)
        events['stood'] = spin_until(executor, lambda: probe.truth[-1][2] == 0.0, 5.0)
        probe.watch_outputs(False)
        events['injected'] = injected
        events['reports'] = {n: probe.report(n, events['start_ns']) for n in consumers}
        events['trace'] = _trace(probe)
    return Session(probe, logs, events, {n: p.returncode for n, p in procs.items()})


def test_a_second_publisher_on_any_loop_topic_stops_the_loop_and_none_of_its_samples_counts(
        intruders_session: Session) -> None:
    """Every consumer says so in ERROR, naming the topic and the publisher count.

    The intruders' NaN and malformed samples reach nothing downstream; the cart stops.
    """
    s = intruders_session
    injected = set(s.events['injected'])
    assert not injected & {c[0] for c in s.probe.commands}
    assert not injected & set(s.probe.pulse_stamps)
    assert not injected & set(s.probe.applied_stamps)
    assert s.events['reported'], s.events['reports']
    for topic, names in CONSUMED.items():
        for name in names:
            log = s.logs['controller' if name == '/cip/controller' else 'rig']
            assert f'2 publishers on /cip/{topic}, where only its owner may publish' in log, \
                (name, topic)
    for name, report in s.events['reports'].items():
        assert report is not None and report.level is Health.ERROR, (name, report)
        assert report.message.startswith('2 publishers on /cip/') or \
            'fault: 2 publishers on' in report.message or name == '/cip/stepper_driver', report
    assert s.events['stood'], s.events['trace']
    assert 'the pulse generator stops the cart' in s.logs['rig']


def test_runtime_alpha_and_k_sw_rejections_keep_it_balanced(faults_session: Session) -> None:
    s = faults_session
    reasons = []
    for name, value, result in s.events['parameter_results']:
        assert not result.successful, (name, value)
        assert name in result.reason and str(value) in result.reason, result.reason
        reasons.append(result.reason)
    assert '1.0' in reasons[0] and '0.0' in reasons[1]  # the limits of alpha's range
    assert 'k_sw' in reasons[2] and '0.001' in reasons[2]  # k_sw's range
    assert s.events['parameters_after'] == [0.7, 1.0]
    assert s.events['balanced_after_parameters'], s.events['trace']


def _plant_pause_s(s: Session) -> float:
    """How long the plant paused after the kill (s), from its ``paused_ms`` reports.

    The newest report less the last one before the kill. The plant shares its process
    with the stepper driver; while that process does not run, the simulated cart
    stands still with it (one sample per tick), and the stop takes that much longer on
    the wall clock only.
    """
    kill = s.events['kill_ns']
    after = s.probe.report('/cip/plant_sim', kill)
    assert after is not None, 'no plant report after the kill'
    before = [r for received, r in s.probe.reports
              if received < kill and _node_of(r) == '/cip/plant_sim']
    start = float(before[-1].value('paused_ms')) if before else 0.0
    return max(0.0, float(after.value('paused_ms')) - start) * 1e-3


def _pauses(s: Session) -> str:
    """How long the rig paused after the kill, for the stop-time assertions' messages."""
    truth = s.probe.truth_array()
    after = truth[truth[:, 0] >= s.events['kill_ns'], 0]
    gap = np.max(np.diff(after)) * 1e-6 if len(after) > 1 else math.nan
    return (f'longest gap between ground-truth samples after the kill {gap:.1f} ms; '
            f'the plant paused {_plant_pause_s(s) * 1e3:.1f} ms after the kill')


def _settle_after_kill(probe: FaultProbe, executor: EventsExecutor) -> None:
    """Wait for a standing cart, then for a plant report made after that.

    Long enough for the pauses of the rig process seen right after a kill (1 s, then
    2 s, while these tests ran over shared memory; see cip_ros.ros.transport), so the
    stop and the plant's ``paused_ms`` are both in should a loaded machine pause it.
    """
    spin_until(executor, lambda: probe.truth[-1][2] == 0.0, 8.0)
    still = time.time_ns()
    assert spin_until(executor, lambda: probe.report('/cip/plant_sim', still) is not None,
                      3.0), 'no plant report after the cart stood'


def test_node_processes_use_no_shared_memory_under_localhost_discovery(
        faults_session: Session) -> None:
    """Localhost-only discovery, but over loopback UDP, without shared memory.

    The module runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, for which rmw_fastrtps
    adds Fast DDS's shared memory; the cip_ros processes run that discovery from their
    loopback UDP profile instead (cip_ros.ros.transport). The test process is a plain
    LOCALHOST participant, with shared memory: that it got the loop's samples shows the
    two kinds talk.
    """
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    threads = faults_session.events['threads']
    assert set(threads) == {'rig', 'controller', 'recorder'}
    for name, names in threads.items():
        assert fastdds_transports(names) == {'udp'}, (name, sorted(names))
    assert 'shm' in fastdds_transports(thread_names(os.getpid()))
    assert len(faults_session.probe.truth) > 1000


def test_killed_controller_stops_the_cart_within_the_bound(faults_session: Session) -> None:
    s = faults_session
    stop = stop_time_s(s.probe.truth_array(), s.events['kill_ns'])
    # Within the bound in the simulation's time: the wall-clock stop less any pause of
    # the plant's (and stepper driver's) process, in which the simulated cart stood too.
    assert stop - _plant_pause_s(s) <= STOP_BOUND_S, (stop, _pauses(s))
    stepper = s.events['reports_after_kill']['/cip/stepper_driver']
    assert stepper.value('watchdog') == 'stopped' and stepper.level is Health.WARN
    # The plant reports that the loop misses its samples: every one of a period (how many
    # the period had depends on pauses of the plant's process, not on the loop).
    plant = s.events['reports_after_kill']['/cip/plant_sim']
    assert int(plant.value('missed_last_period')) == int(plant.value('samples_last_period')) > 0
    assert plant.level is Health.WARN
    assert 'the loop missed' in s.logs['rig']
    # The longest tick interval is at least the mean one, the period.
    assert float(plant.value('longest_tick_interval_ms')) >= 0.99 * 1e3 / RATE_HZ
    print(f'controller killed: cart stopped {stop * 1e3:.1f} ms later '
          f'(bound {STOP_BOUND_S * 1e3:.0f} ms); {_pauses(s)}')


def test_bag_recorded_through_the_faults_is_readable_and_complete(
        faults_session: Session) -> None:
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from cip_ros.analysis import load_run

    s = faults_session
    assert s.codes['recorder'] == 0, s.logs['recorder']
    bag = s.events['bag']
    # The analysis library's fast path (it trusts the MCAP chunk index, which a SIGINT
    # inside a write used to leave pointing past the records), then two other readers.
    run = load_run(bag)
    with next(Path(bag).glob('*.mcap')).open('rb') as f:  # and the independent mcap reader
        assert sum(1 for _ in make_reader(f).iter_messages()) == sum(
            series.count for series in run.topics.values())
    kill = s.events['kill_ns']
    truth, commands = run.series('ground_truth/state'), run.series('command')
    assert truth.stamp_ns is not None and commands.stamp_ns is not None
    # Up to the fault the bag holds every sample the probe saw, and every command;
    # "every" up to what reliable transport loses when two cores are saturated (the
    # probe, a reliable subscriber too, loses a few then as well).
    first = int(truth.stamp_ns.min())
    assert first <= s.probe.truth[0][0], f'the bag starts {first - s.probe.truth[0][0]} ns late'
    seen_truth = {t[0] for t in s.probe.truth if first <= t[0] < kill}
    seen_commands = {c[0] for c in s.probe.commands if first <= c[0] < kill}
    in_bag = set(truth.stamp_ns.tolist())
    assert len(seen_truth - in_bag) <= 0.01 * len(seen_truth), len(seen_truth - in_bag)
    command_stamps = set(commands.stamp_ns.tolist())
    assert len(seen_commands - command_stamps) <= 0.01 * len(seen_commands)
    # No hole up to the fault: where the bag has no sample for 50 ms, neither had the
    # probe (the real-time plant itself can stall that long on two saturated cores).
    before = np.sort(truth.stamp_ns[truth.stamp_ns < kill])
    seen = np.sort(np.fromiter(seen_truth, dtype=np.int64))
    for i in np.flatnonzero(np.diff(before) > 50e6):
        inside = np.count_nonzero((seen > before[i]) & (seen < before[i + 1]))
        assert inside == 0, (inside, before[i + 1] - before[i])
    assert len(before) >= 0.5 * (kill - first) * 1e-9 * RATE_HZ
    assert np.count_nonzero(truth.stamp_ns > kill) > 0.5 * RATE_HZ  # and on after it
    gaps = {t: np.max(np.diff(np.sort(st[st > kill]))) * 1e-6 for t in (
        'ground_truth/state', 'encoder/counts', 'state_estimate')
        if (st := run.series(t).stamp_ns) is not None}
    print('bag after the kill, longest gap: ' + ', '.join(f'{t} {g:.1f} ms'
                                                         for t, g in gaps.items()))
    for topic in ('encoder/counts', 'joint_states', 'state_estimate', 'stepper/command',
                  'stepper/applied_acceleration'):
        stamps = run.series(topic).stamp_ns
        assert stamps is not None and np.count_nonzero(stamps < kill) > 0.5 * len(seen_truth)
    # The fault itself is in the bag: the stepper's watchdog stop on /diagnostics.
    with AnyReader([Path(bag)]) as reader:
        connections = [c for c in reader.connections if c.topic == '/diagnostics']
        statuses = [status for _, _, raw in reader.messages(connections=connections)
                    for status in reader.deserialize(raw, 'diagnostic_msgs/msg/DiagnosticArray'
                                                     ).status]
    stepper = [st for st in statuses if st.name == 'stepper_driver: pulses']
    assert any(kv.key == 'watchdog' and kv.value == 'stopped' for st in stepper
               for kv in st.values)


def _kill_when_fast(probe: FaultProbe, executor: EventsExecutor,
                    process: subprocess.Popen[bytes], events: dict[str, Any]) -> None:
    """SIGKILL ``process`` once the cart moves at 0.2 m/s (the initial transient)."""
    fast = spin_until(executor, lambda: abs(probe.truth[-1][2]) > 0.2, 5.0)
    assert fast, f'the cart never moved at 0.2 m/s; {_trace(probe)}'
    events['speed_at_kill'] = probe.truth[-1][2]
    events['kill_ns'] = time.time_ns()
    process.send_signal(signal.SIGKILL)


@pytest.fixture(scope='module')
def estimator_kill_session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    """Kill the estimator while the cart moves fast in the initial transient."""
    return _estimator_kill(tmp_path_factory.mktemp('estimator_kill'))


def _estimator_kill(tmp: Path) -> Session:
    events: dict[str, Any] = {}
    separate = ('state_estimator', 'controller')
    with running_graph(tmp, separate) as (probe, executor, procs, logs):
        _kill_when_fast(probe, executor, procs['state_estimator'], events)
        spin_until(executor, lambda: (r := probe.report('/cip/controller')) is not None
                   and r.value('state') == 'tripped', 3.0)
        events['arm'] = call(executor, probe.arm_client.call_async(Trigger.Request()))
        events['controller'] = probe.report('/cip/controller')
        _settle_after_kill(probe, executor)
    return Session(probe, logs, events, {n: p.returncode for n, p in procs.items()})


def test_killed_estimator_stops_the_cart_within_the_bound(
        estimator_kill_session: Session) -> None:
    s = estimator_kill_session
    stop = stop_time_s(s.probe.truth_array(), s.events['kill_ns'])
    speed = abs(s.events['speed_at_kill'])
    # The ramp alone takes |v| / a_max; the bound allows for v_max.
    assert speed / 20.0 - 0.002 <= stop, (stop, speed)
    assert stop - _plant_pause_s(s) <= STOP_BOUND_S, (stop, _pauses(s))
    controller = s.events['controller']
    assert controller.value('state') == 'tripped' and controller.level is Health.ERROR
    assert 'state estimate stale' in controller.value('reason')
    assert not s.events['arm'].success
    assert 'stale' in s.events['arm'].message
    print(f'estimator killed at {speed:.2f} m/s: cart stopped {stop * 1e3:.1f} ms later '
          f'(bound {STOP_BOUND_S * 1e3:.0f} ms); {_pauses(s)}')


PULSE_STOP_BOUND_S = stop_time_bound_s(
    float(ALL_SPECS['safety.pulse_timeout_s'].default), StepperConfig().max_velocity_m_s,
    StepperConfig().max_acceleration_m_s2)
"""Stepper driver killed: the plant's pulse generator times out and ramps down (s)."""


@pytest.fixture(scope='module')
def stepper_kill_session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    """Kill the stepper driver while the cart moves fast in the initial transient."""
    return _stepper_kill(tmp_path_factory.mktemp('stepper_kill'))


def _stepper_kill(tmp: Path) -> Session:
    events: dict[str, Any] = {}
    with running_graph(tmp, ('stepper_driver',)) as (probe, executor, procs, logs):
        _kill_when_fast(probe, executor, procs['stepper_driver'], events)
        _settle_after_kill(probe, executor)
    return Session(probe, logs, events, {n: p.returncode for n, p in procs.items()})


def test_killed_stepper_driver_stops_the_cart_within_the_bound(
        stepper_kill_session: Session) -> None:
    s = stepper_kill_session
    stop = stop_time_s(s.probe.truth_array(), s.events['kill_ns'])
    speed = abs(s.events['speed_at_kill'])
    assert speed / 20.0 <= stop, (stop, speed)
    assert stop - _plant_pause_s(s) <= PULSE_STOP_BOUND_S, (stop, _pauses(s))
    assert 'safety.pulse_timeout_s: the pulse generator ramps the cart to a stop' in \
        s.logs['rig']
    assert 'pulse generator: cart stopped' in s.logs['rig']
    print(f'stepper driver killed at {speed:.2f} m/s: cart stopped {stop * 1e3:.1f} ms '
          f'later (bound {PULSE_STOP_BOUND_S * 1e3:.0f} ms); {_pauses(s)}')


PAUSE_S = 0.1
"""The stepper driver's process is stopped this long: past ``safety.pulse_timeout_s``."""


@pytest.fixture(scope='module')
def pause_session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    """Stop the stepper driver's process (SIGSTOP) for PAUSE_S while it balances."""
    return _pause(tmp_path_factory.mktemp('pause'))


def _pause(tmp: Path) -> Session:
    events: dict[str, Any] = {}
    with running_graph(tmp, ('stepper_driver',)) as (probe, executor, procs, logs):
        _wait_balanced(probe, executor)
        stepper = procs['stepper_driver']
        events['pause_ns'] = time.time_ns()
        stepper.send_signal(signal.SIGSTOP)
        time.sleep(PAUSE_S)
        stepper.send_signal(signal.SIGCONT)
        for node in ('controller', 'stepper_driver', 'plant_sim'):
            spin_until(executor, lambda n=node: (r := probe.report(f'/cip/{n}')) is not None
                       and r.level is Health.ERROR, 5.0)
            events[node] = probe.report(f'/cip/{node}')
        events['stopped_ns'] = time.time_ns()
        spin_for(executor, 1.0)
        events['arm'] = call(executor, probe.arm_client.call_async(Trigger.Request()))
    return Session(probe, logs, events, {n: p.returncode for n, p in procs.items()})


def test_a_paused_stepper_driver_stops_the_simulated_loop_as_a_whole(
        pause_session: Session) -> None:
    """The pulse generator's timeout stops the cart, and every node of the loop knows it.

    The plant's pulse generator counts silence in samples (a pause of its own process is
    not silence), so the pause is the stepper driver's: the generator ramps the cart to
    rest and disarms (``device/armed`` false), the controller trips with that reason, the
    stepper driver holds instead of following on from where its pause left it, and the
    cart stands until the operator arms again (refused here: the pendulum has fallen).
    """
    s = pause_session
    controller, stepper, plant = (s.events[n] for n in ('controller', 'stepper_driver',
                                                        'plant_sim'))
    assert controller is not None and controller.level is Health.ERROR, controller
    assert 'device stopped following the stepper commands' in controller.value('reason')
    assert stepper is not None and stepper.level is Health.ERROR, stepper
    assert 'device/armed' in stepper.message
    assert plant is not None and plant.level is Health.ERROR, plant
    assert 'pulse generator stopped the cart' in plant.message
    assert plant.value('pulses_armed') == 'false'
    truth = s.probe.truth_array()
    standing = truth[truth[:, 0] >= s.events['stopped_ns']]
    assert len(standing) > 100 and np.all(standing[:, 2] == 0.0), 'the cart moved again'
    assert not s.events['arm'].success
    assert 'follows commands again only from rest' in s.logs['rig']


def _quiet(probe: FaultProbe) -> bool:
    """Cart slow, pendulum near upright and slow: a disarm now leaves a re-armable state."""
    _, _, v, theta, rate = probe.truth[-1]
    return abs(v) < 0.02 and abs(theta) < 0.02 and abs(rate) < 0.1


@pytest.fixture(scope='module')
def arming_session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    """Disarm, re-arm from a safe state, then push the pendulum past the fall threshold."""
    return _arming(tmp_path_factory.mktemp('arming'))


def _arming(tmp: Path) -> Session:
    events: dict[str, Any] = {}
    with running_graph(tmp, ('controller',)) as (probe, executor, procs, logs):
        _wait_balanced(probe, executor)
        assert spin_until(executor, lambda: _quiet(probe), 10.0), _trace(probe)
        events['disarm_ns'] = time.time_ns()
        events['disarm'] = call(executor, probe.disarm_client.call_async(Trigger.Request()))
        # Re-arm as soon as the cart stands and the estimate has settled (a few tries);
        # the pendulum, uncontrolled, is still near upright for a few hundred ms.
        assert spin_until(executor, lambda: probe.truth[-1][2] == 0.0, 1.0)
        events['first_arm_ns'] = time.time_ns()
        attempts = []
        for _ in range(30):
            attempts.append(call(executor, probe.arm_client.call_async(Trigger.Request())))
            if attempts[-1].success:
                break
            spin_for(executor, 0.01)
        events['arm_attempts'] = attempts
        events['rearm_ns'] = time.time_ns()
        spin_for(executor, 2.5)
        events['balanced_after_rearm'] = _balanced(probe, 1.0)
        # Push: theta_dot += 10 rad/s.
        events['push_ns'] = time.time_ns()
        probe.push_pub.publish(Float64(data=10.0))
        spin_until(executor, lambda: (r := probe.report('/cip/controller')) is not None
                   and r.value('state') == 'tripped', 3.0)
        events['controller'] = probe.report('/cip/controller')
        events['arm_after_fall'] = call(executor, probe.arm_client.call_async(
            Trigger.Request()))
        spin_for(executor, 0.3)
        events['trace'] = _trace(probe)
    return Session(probe, logs, events, {n: p.returncode for n, p in procs.items()})


def test_disarm_stops_the_cart_and_rearming_from_a_safe_state_balances(
        arming_session: Session) -> None:
    s = arming_session
    truth = s.probe.truth_array()
    assert s.events['disarm'].success and s.events['disarm'].message == 'disarmed'
    first_arm = s.events['first_arm_ns']
    stop = stop_time_s(truth[truth[:, 0] < first_arm], s.events['disarm_ns'])
    assert stop <= STOP_BOUND_S, stop
    # No command between the disarm and the first arm request.
    between = [c for c in s.probe.commands
               if s.events['disarm_ns'] + 5e6 < c[1] < first_arm]
    assert not between
    attempts = s.events['arm_attempts']
    assert attempts[-1].success and attempts[-1].message == 'armed', \
        [a.message for a in attempts]
    assert all(a.message.startswith('cannot arm: ') for a in attempts[:-1])
    assert s.events['balanced_after_rearm'], s.events['trace']


def test_push_past_the_fall_threshold_disarms_and_stops_the_cart(
        arming_session: Session) -> None:
    s = arming_session
    truth = s.probe.truth_array()
    after = truth[truth[:, 0] >= s.events['push_ns']]
    fell = after[np.abs(after[:, 3]) > 0.5]
    assert len(fell), 'the pendulum did not pass the threshold'
    controller = s.events['controller']
    assert controller.value('state') == 'tripped' and controller.level is Health.ERROR
    assert 'pendulum fell' in controller.value('reason')
    # The controller tripped soon after the true angle passed the threshold (its
    # estimate lags a push: the Kalman filter expects no such impulse), and the cart
    # stood within the bound of the last command.
    last_command = max(c for c in s.probe.commands if c[1] > s.events['push_ns'])
    lag = (last_command[1] - fell[0, 0]) * 1e-9
    assert lag < 0.1, lag
    stop = stop_time_s(truth, last_command[0])
    assert stop <= STOP_BOUND_S, stop
    arm = s.events['arm_after_fall']
    assert not arm.success and 'safety.arm_angle_rad' in arm.message


# Start-up with a bad parameter file --------------------------------------------------

BAD_FILES = {
    'controller': ('k_sw: 0.0', ('k_sw', '0.0', '0.001')),
    'state_estimator': ('model:\n      half_length_m: -0.34', ('half_length_m', '-0.34', '0')),
    'stepper_driver': ('safety:\n      command_timeout_s: 5.0', ('command_timeout_s', '5.0',
                                                                 '1')),
    'encoder_driver': ('encoder:\n      cart_counts_per_m: 0.0', ('cart_counts_per_m', '0.0',
                                                                  '> 0')),
    'plant_sim': ('safety:\n      end_stop_m: -0.5', ('end_stop_m', '-0.5', '0')),
}


def test_bad_parameter_files_exit_nonzero_naming_value_and_limit(tmp_path: Path) -> None:
    procs = {}
    extra = {'controller_design': ('controller', 'q_diag: [0.0, 0.0, 0.0, 0.0, 0.0]',
                                   ('no design for q_diag = [0.0, 0.0, 0.0, 0.0, 0.0]',
                                    'not stab')),
             'controller_arming': ('controller', 'safety:\n      arm_angle_rad: 0.6',
                                   ('arm_angle_rad = 0.6 must be < safety.fall_angle_rad',))}
    cases = {k: (k, *v) for k, v in BAD_FILES.items()} | extra
    for key, (exe, body, _) in cases.items():
        path = tmp_path / f'{key}.yaml'
        path.write_text(f'/**:\n  ros__parameters:\n    {body}\n')
        procs[key] = subprocess.Popen(
            [str(Path(sys.executable).parent / exe), '--ros-args', '--params-file', str(path)],
            env=ros_env(private_domain_id()), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
    for key, proc in procs.items():
        out, _ = proc.communicate(timeout=60)
        words = cases[key][2]
        assert proc.returncode != 0, (key, out)
        assert all(w in out for w in words), (key, out)
