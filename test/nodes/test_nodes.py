"""In-process node tests: the composed graph on one EventsExecutor."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator, Sequence
import contextlib
import dataclasses
import os

from graph_tools import (
    fresh_domain_id,
    private_domain_id,
    Probe,
    ros_context,
    spin_for,
    spin_until,
)
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from rig_tools import LOOP_RT_PRIORITY, NO_REAL_TIME
from sensor_msgs.msg import JointState

from cip_ros.core.config import Config, load_config, PlantEffects
from cip_ros.core.records import JointPositions, StepperCommand
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.scenarios import config_dir, Scenario
from cip_ros.core.scheduling import LOOP_THREADS, real_time_allowed, RealtimeRequest
from cip_ros.graph.description import GraphArguments
from cip_ros.nodes.controller import ControllerNode
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.nodes.sim_graph import compose, plant_finished
from cip_ros.nodes.state_estimator import StateEstimator
from cip_ros.nodes.stepper_driver import StepperDriverNode
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.housekeeping import HOUSEKEEPING
from cip_ros.ros.spin import spin_nodes


def _run_graph(monkeypatch: pytest.MonkeyPatch, ros_args: list[str],
               make_probe: Callable[[], Probe] = Probe,
               nodes: list[Node] | None = None) -> tuple[Probe, list[Node]]:
    """Run the composed graph plus a probe; return the probe and the graph's nodes.

    ``nodes`` (when given) fills with the nodes as they are made.
    """
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    nodes = nodes if nodes is not None else []
    factories = compose(GraphArguments(), [make_probe], nodes)
    code = spin_nodes(factories, ['--ros-args', '-p', 'sim.wait_for_subscribers:=2', *ros_args],
                      until=plant_finished)
    assert code == 0
    probe = nodes[-1]
    assert isinstance(probe, Probe)
    return probe, nodes[:-1]


@pytest.mark.parametrize('controller', ['ilqr', 'smc'])
def test_lockstep_graph_equals_offline_runner(monkeypatch: pytest.MonkeyPatch,
                                              stabilization: Scenario,
                                              controller: str) -> None:
    probe, _ = _run_graph(monkeypatch, ['-p', 'sim.duration_s:=4.0',
                                        '-p', f'controller_type:={controller}'])
    _, truth, commands = probe.arrays()
    config = Config()
    config = dataclasses.replace(config, controller=dataclasses.replace(
        config.controller, controller_type=controller))
    ref = run_closed_loop(config, stabilization, duration_s=4.0)
    assert truth.shape == ref.true_state.shape
    # Sample by sample, to the last bit.
    np.testing.assert_array_equal(truth, ref.true_state)
    np.testing.assert_array_equal(commands, ref.command_m_s2)


def test_lockstep_graph_with_the_rig_like_plant_equals_offline_runner(
        monkeypatch: pytest.MonkeyPatch, stabilization: Scenario) -> None:
    """config/rig_like.yaml as a second parameters file: every plant effect reaches plant_sim."""
    files = [config_dir() / 'cip_ros.yaml', config_dir() / 'rig_like.yaml']
    probe, _ = _run_graph(monkeypatch, [*(a for f in files for a in ('--params-file', str(f))),
                                        '-p', 'sim.duration_s:=3.0'])
    _, truth, commands = probe.arrays()
    config = load_config(files[1], load_config(files[0]))
    assert config.effects != PlantEffects()  # the file turns effects on
    ref = run_closed_loop(config, stabilization, duration_s=3.0)
    np.testing.assert_array_equal(truth, ref.true_state)
    np.testing.assert_array_equal(commands, ref.command_m_s2)


def test_controller_switch_on_a_running_graph_is_bumpless(
        monkeypatch: pytest.MonkeyPatch) -> None:
    nodes: list[Node] = []

    def switch(probe: Probe, n: int, u: float) -> None:
        if n == 1500:
            controller = next(x for x in nodes if isinstance(x, ControllerNode))
            result = controller.set_parameters([Parameter('controller_type',
                                                          value='ilqr')])[0]
            assert result.successful, result.reason

    probe, graph = _run_graph(monkeypatch, ['-p', 'sim.duration_s:=3.0',
                                            '-p', 'controller_type:=smc'],
                              lambda: Probe(on_command=switch), nodes)
    controller = next(x for x in graph if isinstance(x, ControllerNode))
    assert controller.params.config.controller.controller_type == 'ilqr'
    _, truth, u = probe.arrays()
    du = np.abs(np.diff(u))
    # The step at the switch (command 1500 -> 1501) is no larger than the loop's
    # ordinary sample-to-sample changes before it.
    assert du[1500] <= np.percentile(du[1000:1500], 99) + 1e-9
    assert np.max(np.abs(truth[-500:, 2])) < 0.05


def test_runtime_parameter_changes_are_validated(monkeypatch: pytest.MonkeyPatch) -> None:
    import rclpy
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    rclpy.init()
    try:
        node = ControllerNode()
        k_before = list(node.get_parameter('gains.k').value)
        # The descriptor's range (rclpy's message) or the core's check: either names
        # the parameter, the value and the limit.
        for name, value, words in (('alpha', 1.5, ('alpha', '1.5', '1.0')),
                                   ('alpha', 0.0, ('alpha = 0.0 must be > 0',)),
                                   ('alpha', -0.1, ('alpha', '-0.1', '0.0')),
                                   ('k_sw', 0.0, ('k_sw', '0.0', '0.001')),
                                   ('gains.k', [1.0] * 5, ('computed by the node',))):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful
            assert all(w in result.reason for w in words), result.reason
        assert node.get_parameter('alpha').value == 0.7
        assert node.params.config.controller.alpha == 0.7
        result = node.set_parameters([Parameter('q_diag', value=[0.1, 0.001, 0.05, 0.002,
                                                                  0.1])])[0]
        assert result.successful
        assert list(node.get_parameter('gains.k').value) != k_before
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_estimator_keeps_its_estimate_unless_its_design_changes(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import rclpy
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    rclpy.init()
    try:
        node = StateEstimator()
        first = node.estimator
        assert node.set_parameters([Parameter('safety.max_input_age_s', value=0.05)])[0] \
            .successful
        assert node.estimator is first and node._max_age_ns == 50_000_000
        assert node.set_parameters([Parameter('estimator.cart_accel_noise_m_s2',
                                              value=0.05)])[0].successful
        assert node.estimator is not first
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


@pytest.fixture
def in_process_realtime() -> Iterator[list[str]]:
    """The graph's real-time set-up in this process where allowed, undone afterwards.

    Memory is not locked (the test process lives on); the loop threads that joined go back
    to normal scheduling, so the rest of the suite does not run in a real-time class.
    """
    args = ['-p', f'realtime.priority:={LOOP_RT_PRIORITY}', '-p',
            'realtime.lock_memory:=false'] if real_time_allowed() else []
    try:
        yield args
    finally:
        for tid in list(LOOP_THREADS.threads):
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            LOOP_THREADS.forget(tid)
        LOOP_THREADS.set_up(RealtimeRequest())


def test_realtime_graph_balances(monkeypatch: pytest.MonkeyPatch,
                                 in_process_realtime: list[str]) -> None:
    nodes: list[Node] = []
    held_before = HOUSEKEEPING.held_total
    probe, graph = _run_graph(monkeypatch, ['-p', 'mode:=realtime', '-p', 'sim.duration_s:=4.0',
                                            *in_process_realtime], nodes=nodes)
    plant = graph[0]
    assert isinstance(plant, PlantSim)
    stats = plant.cycle_statistics()
    print(stats)
    # Wall-clock scheduling on a shared machine: most cycles, not all, get a new command
    # (the benchmark measures the fractions); the pendulum must stay up.
    assert stats['applied'] + stats['missed'] == stats['cycles'] == 4000
    assert stats['in_time'] + stats['late'] == stats['applied']
    if stats['applied_fraction'] <= 0.9 and not in_process_realtime:
        pytest.xfail(f'{stats["applied_fraction"]:.1%} of the cycles applied: {NO_REAL_TIME}')
    assert stats['applied_fraction'] > 0.9
    _, truth, _ = probe.arrays()
    assert len(truth) == 4001
    assert np.max(np.abs(truth[:, 2])) <= 0.125
    assert np.max(np.abs(truth[-1000:, 2])) < 0.03
    assert stats['replies'] > 0.8 * 4000
    # The status reports (1 s) and commander counts (0.1 s) fell due while samples flowed:
    # they waited for a chain's end instead of running inside one, and then ran.
    assert HOUSEKEEPING.held_total - held_before >= 15
    assert all(n.diagnostics is not None and n.diagnostics.last is not None
               for n in graph if isinstance(n, CipNode))


def test_timers_that_are_reset_have_clocks_of_their_own(monkeypatch: pytest.MonkeyPatch) -> None:
    """Timers that their nodes reset run on clocks no other timer of the process uses.

    They are the plant's real-time tick and the stepper's stop ramp. rclpy's
    EventsExecutor would otherwise dispatch the other timers of that clock twice around
    each reset, the second time early, and then skip a period.
    """
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    users: Counter[int] = Counter()
    resettable: list[int] = []

    def inspect(nodes: Sequence[Node]) -> Future[bool]:
        users.update(id(t.clock) for n in nodes for t in n.timers)
        plant = next(n for n in nodes if isinstance(n, PlantSim))
        stepper = next(n for n in nodes if isinstance(n, StepperDriverNode))
        resettable.extend(id(t.clock) for t in (plant._timer, stepper._ramp_timer))
        done = Future[bool]()
        done.set_result(True)
        return done

    assert spin_nodes(compose(GraphArguments()), ['--ros-args', '-p', 'mode:=realtime'],
                      until=inspect) == 0
    assert len(resettable) == 2 and sum(users.values()) > 5
    assert [users[c] for c in resettable] == [1, 1]


class _StepperStub(Node):
    """Answers each encoder sample at a constant step rate, at once or one sample late.

    ``late``: the reply to sample k goes out when sample k + 1 arrives, so it reaches the
    plant after the tick that ended sample k, always (an extreme of the five-process
    layout). Each reply issues ``RATE_HZ * dt`` more microsteps.
    """

    RATE_HZ = 2000.0

    def __init__(self, late: bool) -> None:
        super().__init__('stepper_stub', namespace='/cip')
        self.late = late
        self.total = 0
        self._held: int | None = None
        self.pub = self.create_publisher(JointState, 'stepper/command', 10)
        self.create_subscription(JointState, 'encoder/counts', self._on_counts, 10)

    def _on_counts(self, msg: JointState) -> None:
        stamp = conv.stamp_to_ns(msg.header.stamp)
        answer: int | None = stamp
        if self.late:
            answer, self._held = self._held, stamp
        if answer is None:
            return
        self.total += 2  # RATE_HZ * 1 ms
        command = StepperCommand(self.RATE_HZ, self.total, 0.0, False, False)
        self.pub.publish(conv.stepper_to_msg(command, conv.ns_to_stamp(answer)))


@pytest.mark.parametrize('late', [False, True])
def test_realtime_plant_runs_each_interval_at_the_newest_command(
        monkeypatch: pytest.MonkeyPatch, late: bool) -> None:
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    nodes: list[Node] = []

    def make(cls: Callable[[], Node]) -> Callable[[], Node]:
        return lambda: nodes.append(cls()) or nodes[-1]  # type: ignore[func-returns-value]

    code = spin_nodes([make(PlantSim), make(lambda: _StepperStub(late))],
                      ['--ros-args', '-p', 'mode:=realtime', '-p', 'sim.duration_s:=1.0'],
                      until=lambda made: made[0].finished)  # type: ignore[attr-defined]
    assert code == 0
    plant = nodes[0]
    assert isinstance(plant, PlantSim)
    stats = plant.cycle_statistics()
    assert stats['cycles'] == 1000
    # A late reply is applied (the cart follows the stub's rate), and counted as late.
    assert stats['applied_fraction'] > 0.8, stats
    if late:
        assert stats['late'] > 0.8 * stats['cycles'] and stats['in_time'] < 0.05 * 1000
        assert stats['latency_median_ms'] > 0.5  # a whole tick, less the timer's jitter
    else:
        assert stats['in_time'] > 0.8 * stats['cycles'] and stats['late'] < 0.1 * 1000
        # Well inside the tick it answers (1 ms), below a late reply's whole tick: 0.2 ms
        # in a typical run, 0.51 ms seen under load.
        assert stats['latency_median_ms'] < 0.8
    # Each applied command sets the plant's count to the stub's: near 2 per sample (the
    # stub answered the held samples before the start too).
    assert plant.gate.held >= 1
    assert plant.rig.plant.total_microsteps > 0.8 * 2 * 1000
    assert plant.rig.plant.total_microsteps <= 2 * (1000 + plant.gate.held)
    assert 'end-to-end latency median' in plant.summary()


def test_a_late_joining_tool_gets_live_data_only() -> None:
    """Loop publishers are volatile: a subscriber that joins late gets no stale samples."""
    from rclpy.experimental.events_executor import EventsExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from cip_ros.ros.qos import LOOP_PUBLISHER_QOS

    with ros_context(private_domain_id()) as context:
        node = Node('publisher', namespace='/cip', context=context)
        pub = node.create_publisher(JointState, 'joint_states', LOOP_PUBLISHER_QOS)
        early = Node('early', namespace='/cip', context=context)
        early_seen: list[int] = []
        early.create_subscription(JointState, 'joint_states',
                                  lambda m: early_seen.append(conv.stamp_to_ns(m.header.stamp)),
                                  QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        executor = EventsExecutor(context=context)
        for n in (node, early):
            executor.add_node(n)
        assert spin_until(executor, lambda: pub.get_subscription_count() == 1, 5.0)
        for k in range(1, 11):
            pub.publish(conv.positions_to_msg(JointPositions(0.001 * k, 0.0), conv.ns_to_stamp(k)))
        assert spin_until(executor, lambda: len(early_seen) == 10, 5.0)
        # A tool joining now, asking for history the way `ros2 topic echo` adapts to a
        # transient-local publisher, and one asking for none.
        late = Node('late_tool', namespace='/cip', context=context)
        seen: dict[str, list[int]] = {'transient_local': [], 'volatile': []}
        for name, durability in (('transient_local', DurabilityPolicy.TRANSIENT_LOCAL),
                                 ('volatile', DurabilityPolicy.VOLATILE)):
            late.create_subscription(
                JointState, 'joint_states',
                lambda m, name=name: seen[name].append(conv.stamp_to_ns(m.header.stamp)),
                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=durability))
        executor.add_node(late)
        assert spin_until(executor, lambda: pub.get_subscription_count() == 2, 5.0)
        spin_for(executor, 0.3)
        for k in range(11, 14):
            pub.publish(conv.positions_to_msg(JointPositions(0.001 * k, 0.0), conv.ns_to_stamp(k)))
        spin_until(executor, lambda: len(seen['volatile']) == 3, 5.0)
        spin_for(executor, 0.2)
        for n in (node, early, late):
            n.destroy_node()
        executor.shutdown()
    assert early_seen == list(range(1, 14))
    assert seen['volatile'] == [11, 12, 13]   # live data only
    assert seen['transient_local'] == []      # asks for a history nobody keeps: no match


def test_the_controller_designs_once_per_configuration(monkeypatch: pytest.MonkeyPatch) -> None:
    """One design for start, arming and the same configuration set again; one per new one."""
    from cip_ros.core import controllers, design

    calls: Counter[str] = Counter()
    real = design.design_ilqr

    def counted(*args: object, **kwargs: object) -> design.IlqrDesign:
        calls['design_ilqr'] += 1
        return real(*args, **kwargs)  # type: ignore[arg-type]
    monkeypatch.setattr(design, 'design_ilqr', counted)
    monkeypatch.setattr(controllers, 'design_ilqr', counted)
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    nodes: list[Node] = []
    seen: dict[str, int] = {}

    def change(probe: Probe, n: int, u: float) -> None:
        controller = nodes[3]
        if n == 100:
            seen['armed'] = calls['design_ilqr']
            q = list(controller.get_parameter('q_diag').value)
            controller.set_parameters([Parameter('q_diag', value=q)])
            seen['same'] = calls['design_ilqr']
            controller.set_parameters([Parameter('q_diag', value=[2 * q[0], *q[1:]])])
            seen['new'] = calls['design_ilqr']

    code = spin_nodes(compose(GraphArguments(), [lambda: Probe(on_command=change)], nodes),
                      ['--ros-args', '-p', 'sim.wait_for_subscribers:=2',
                       '-p', 'sim.duration_s:=0.3'], until=plant_finished)
    assert code == 0
    assert seen == {'armed': 1, 'same': 1, 'new': 2}, seen
