"""rig_bridge as a managed node: every transition, the refusals, the error path, the commands.

The bridge runs in the test process on an EventsExecutor of its own ROS context and
domain. The devices it moves are ``virtual_rig`` processes, each on a pty of its own,
started together for the module; what they did is read from their traces (the device's
own clock and true state). The refusals, which need no timing, use the device's loop in
a thread of this process. A small loop node stands in for the stepper driver: it
answers each ``encoder/counts`` sample with a ``stepper/command`` from the core's
``StepperDriver``. Deadlines are seconds long (``WAIT_S``) and ``rig.lost_after_s`` is
1 s: the machine is shared and not real-time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import gc
import math
from pathlib import Path
import shutil
import signal
import subprocess
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from graph_tools import call, private_domain_id, ros_context, spin_for, spin_until
from lifecycle_msgs.msg import State as LifecycleStateMsg
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
import pytest
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rig_tools import ProcessRig, start_rigs, ThreadRig
from sensor_msgs.msg import JointState
import serial  # type: ignore[import-untyped]

from cip_ros.core.config import StepperConfig
from cip_ros.core.errors import ConfigError
from cip_ros.core.health import HealthReport
from cip_ros.core.stepper import StepperDriver
from cip_ros.device.protocol import DeviceMode, Fault, Status
from cip_ros.device.virtual import Faults, Reported
from cip_ros.nodes.rig_bridge import RigBridge
from cip_ros.ros import conversions as conv

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 10.0
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


def port_is_free(path: str) -> bool:
    """Whether a serial port can be opened exclusively now (nobody holds it)."""
    try:
        serial.Serial(path, exclusive=True).close()
    except serial.SerialException:
        return False
    return True


class StandInLoop(Node):
    """Answers every encoder sample with a stepper command, as the stepper driver would."""

    def __init__(self, context: Context, accel: Callable[[], float]) -> None:
        super().__init__('stand_in_loop', namespace='/cip', context=context)
        self.accel = accel
        self.driver = StepperDriver(StepperConfig(), 0.001)
        self.samples = 0
        self.answer = True
        self.reports: list[HealthReport] = []
        self.pub = self.create_publisher(JointState, 'stepper/command', 10)
        self.create_subscription(JointState, 'encoder/counts', self._sample, 10)
        self.create_subscription(DiagnosticArray, '/diagnostics',
                                 lambda m: self.reports.extend(conv.msg_to_health(m)), 50)

    def _sample(self, msg: JointState) -> None:
        self.samples += 1
        if self.answer:
            out = self.driver.command(self.accel())
            self.pub.publish(conv.stepper_to_msg(out, msg.header.stamp))

    def bridge_report(self) -> HealthReport | None:
        mine = [r for r in self.reports if r.name == 'rig_bridge: device']
        return mine[-1] if mine else None


class Bench:
    """A bridge, a stand-in loop and an executor on one context."""

    def __init__(self, context: Context, rig: ThreadRig | ProcessRig, accel: float = 0.0,
                 **params: Any) -> None:
        # The device's command timeout is not under test here: 0.2 s rides out the pauses
        # of a shared machine (the device thread shares this process's interpreter lock).
        overrides = {'mode': 'realtime', 'rig.port': rig.path, 'rig.lost_after_s': 1.0,
                     'rig.reply_timeout_s': 2.0, 'rig.command_timeout_s': 0.2,
                     'diagnostics_period_s': 0.1, **params}
        self.rig = rig
        self.bridge = RigBridge(context=context, namespace='/cip', parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.accel = accel
        self.loop = StandInLoop(context, lambda: self.accel)
        self.executor: Executor = EventsExecutor(context=context)
        self.executor.add_node(self.bridge)
        self.executor.add_node(self.loop)
        # As spin_nodes does: a full collection of this process's objects is a pause
        # longer than the device's command timeout.
        gc.collect()
        gc.freeze()

    def configure_and_activate(self) -> None:
        assert self.bridge.trigger_configure() == SUCCESS, self.bridge.device_error
        assert self.bridge.trigger_activate() == SUCCESS, self.bridge.device_error

    def until(self, condition: Callable[[], bool], what: str) -> None:
        session = self.bridge.session
        assert spin_until(self.executor, condition, WAIT_S), (
            f'{what}: not in {WAIT_S} s; the bridge: '
            f'{dict(session.values()) if session is not None else self.bridge.device_error}')

    def close(self) -> None:
        self.executor.shutdown()
        self.bridge.destroy_node()
        self.loop.destroy_node()
        gc.unfreeze()


@pytest.fixture
def context() -> Iterator[Context]:
    with ros_context(private_domain_id()) as ctx:
        yield ctx


@pytest.fixture(scope='module')
def devices(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, ProcessRig]]:
    """The virtual devices of the motion tests, started at once (each its own pty)."""
    folder = tmp_path_factory.mktemp('rigs')
    # Two processes for the module (each takes seconds to start): the tests below use them
    # in file order; the cart's travel adds up on 'still' (+75 mm, back to 0, to the stop).
    rigs = start_rigs(folder, {'main': ['--hold'],
                               'still': ['--hold', '--initial', '0,0,0,0', '--end-stop-m', '0.3']})
    yield rigs
    for rig in rigs.values():
        rig.close()


@pytest.fixture
def rigs() -> Iterator[Callable[..., ThreadRig]]:
    made: list[ThreadRig] = []

    def make(*args: Any, **kwargs: Any) -> ThreadRig:
        made.append(ThreadRig(*args, **kwargs))
        return made[-1]
    yield make
    for rig in made:
        rig.close()


def _change(bench: Bench, client: Any, transition: int) -> bool:
    request = ChangeState.Request()
    request.transition = Transition(id=transition)
    return bool(call(bench.executor, client.call_async(request), WAIT_S).success)


def _spin(bench: Bench) -> Callable[[], None]:
    return lambda: spin_for(bench.executor, 0.01)


def test_every_transition_through_the_lifecycle_services(
        context: Context, devices: dict[str, ProcessRig]) -> None:
    rig = devices['main']
    bench = Bench(context, rig, accel=2.0)
    node = bench.loop
    change: Any = node.create_client(ChangeState, '/cip/rig_bridge/change_state')
    get: Any = node.create_client(GetState, '/cip/rig_bridge/get_state')
    try:
        bench.until(lambda: change.service_is_ready() and get.service_is_ready(),
                    'lifecycle services')
        assert bench.bridge.get_parameter('rig.port').value == rig.path  # declare_config
        state = call(bench.executor, get.call_async(GetState.Request()), WAIT_S)
        assert state.current_state.id == LifecycleStateMsg.PRIMARY_STATE_UNCONFIGURED
        assert _change(bench, change, Transition.TRANSITION_CONFIGURE)
        assert bench.bridge.lifecycle == 'inactive'
        assert not port_is_free(rig.path)  # held exclusively
        spin_for(bench.executor, 0.2)
        assert node.samples == 0  # inactive: no samples
        assert _change(bench, change, Transition.TRANSITION_ACTIVATE)
        fast = rig.wait(lambda r: abs(r.rate_millisteps_s) > 50_000_000, WAIT_S,
                        'the cart at 0.6 m/s', _spin(bench))
        assert fast.mode == DeviceMode.ARMED and node.samples > 10
        bench.until(lambda: (r := bench.loop.bridge_report()) is not None and
                    r.value('lifecycle_state') == 'active', 'an active report')
        report = bench.loop.bridge_report()
        assert report is not None and report.hardware_id.startswith(
            'cip-virtual-rig firmware 0.1.0, protocol 1')
        assert int(report.value('commands_applied')) > 0
        # Deactivate while the cart moves: DISARM, and the outputs are off when it returns.
        moving = rig.last()
        assert _change(bench, change, Transition.TRANSITION_DEACTIVATE)
        stop = rig.wait(lambda r: r.t_us > moving.t_us and
                        not r.status & Status.OUTPUTS_ENABLED, WAIT_S, 'the outputs off')
        assert stop.rate_millisteps_s == 0 and stop.mode == DeviceMode.DISARMED
        assert not stop.faults & Fault.COMMAND_TIMEOUT  # a DISARM, not the timeout
        assert _change(bench, change, Transition.TRANSITION_CLEANUP)
        assert port_is_free(rig.path)
        assert _change(bench, change, Transition.TRANSITION_CONFIGURE)
        assert _change(bench, change, Transition.TRANSITION_INACTIVE_SHUTDOWN)
        assert bench.bridge.lifecycle == 'finalized' and port_is_free(rig.path)
    finally:
        bench.close()


@pytest.mark.parametrize('handoff', ['task', 'timer'])
def test_deactivate_stops_the_cart_within_the_ramp(
        context: Context, devices: dict[str, ProcessRig], handoff: str) -> None:
    rig = devices['still']
    bench = Bench(context, rig, accel=10.0 if handoff == 'task' else -10.0,
                  **{'rig.handoff': handoff})
    try:
        bench.configure_and_activate()
        rig.wait(lambda r: abs(r.rate_millisteps_s) >= 80_000_000, WAIT_S, '1 m/s',
                 _spin(bench))
        before = rig.last()
        assert bench.bridge.trigger_deactivate() == SUCCESS
        stop = rig.wait(lambda r: r.t_us > before.t_us and r.rate_millisteps_s == 0, WAIT_S,
                        'the stop')
        assert stop.mode == DeviceMode.DISARMED and not stop.faults & Fault.COMMAND_TIMEOUT
        # From 1 m/s at the deceleration CONFIG gave (1.05 x 20 m/s^2): 48 ticks, plus the
        # ticks the DISARM spent on the way (the trace's last row lags the device by up to
        # a flush of 20 ticks, and a shared machine delays the frame).
        assert stop.t_us - before.t_us < (48 + 20 + 100) * 1000
        ramp = [r for r in rig.rows if before.t_us <= r.t_us <= stop.t_us and
                r.mode == DeviceMode.RAMPING]
        assert ramp and all(abs(a.rate_millisteps_s) - abs(b.rate_millisteps_s) <= 1_680_000
                            for a, b in zip(ramp, ramp[1:], strict=False))
        assert bench.bridge.session is not None
        assert bench.bridge.session.counters['commands_refused'] == 0
    finally:
        bench.close()


def test_refused_configures_and_activate(context: Context,
                                          rigs: Callable[..., ThreadRig]) -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        (dict(version=2), 'has protocol version 2; this end speaks 1'),
        (dict(reported=Reported(80_000, 4096, 80_000)),
         'pendulum_counts_per_rev = 4096, but encoder.pendulum_counts_per_rev = 1024'),
    ]
    for kwargs, reason in cases:
        rig = rigs(**kwargs)
        bench = Bench(context, rig)
        try:
            assert bench.bridge.trigger_configure() == FAILURE
            assert bench.bridge.lifecycle == 'unconfigured' and port_is_free(rig.path)
            loop = bench.loop
            bench.until(lambda: (r := loop.bridge_report()) is not None and  # noqa: B023
                        r.message.startswith('configure refused'), 'an ERROR report')
            report = loop.bridge_report()
            assert report is not None and report.level == 2 and reason in report.message
        finally:
            bench.close()
    rig = rigs(faults=Faults(driver_fault_at_s=0.0))
    bench = Bench(context, rig)
    try:
        assert bench.bridge.trigger_configure() == SUCCESS
        assert bench.bridge.trigger_activate() == FAILURE
        assert bench.bridge.lifecycle == 'inactive'
        assert bench.bridge.device_error == ('activate refused: not arming: the device is '
                                             'FAULT, not DISARMED')
    finally:
        bench.close()


def test_lockstep_is_refused(context: Context) -> None:
    with pytest.raises(ConfigError, match='a rig runs in real time only'):
        RigBridge(context=context, parameter_overrides=[Parameter('mode', value='lockstep')])


def test_an_end_stop_takes_the_error_path(context: Context,
                                          devices: dict[str, ProcessRig]) -> None:
    rig = devices['still']
    bench = Bench(context, rig, accel=5.0)
    try:
        bench.configure_and_activate()
        bench.until(lambda: bench.bridge.finished.done(), 'the error path')
        assert bench.bridge.device_error == ('the cart reached the positive end stop: the '
                                             'device stopped it (rig.end_stop_mode = stop)')
        stop = rig.wait(lambda r: bool(r.faults & Fault.END_STOP), WAIT_S, 'END_STOP')
        assert stop.mode == DeviceMode.DISARMED and stop.rate_millisteps_s == 0
        assert stop.x_m == pytest.approx(0.3, abs=0.0015)  # one tick past the switch at most
        bench.until(lambda: (r := bench.loop.bridge_report()) is not None and r.level == 2 and
                    'end stop' in r.message, 'an ERROR report naming the end stop')
    finally:
        bench.close()


def test_malformed_commands_are_rejected_and_counted(context: Context,
                                                      devices: dict[str, ProcessRig]) -> None:
    rig = devices['main']
    bench = Bench(context, rig)
    bench.loop.answer = False
    try:
        bench.configure_and_activate()
        before = rig.last()
        for msg in (JointState(name=['cart_stepper'], position=[0.0], velocity=[math.nan]),
                    JointState(name=['wheel'], position=[0.0], velocity=[0.0]),
                    JointState(name=['cart_stepper'], position=[0.5], velocity=[0.0])):
            bench.bridge._on_command(serialize_message(msg))
        assert bench.bridge.log.rejected == 3 and bench.bridge.fault is None
        spin_for(bench.executor, 0.1)
        assert rig.last().steps_total == before.steps_total  # nothing reached the device
    finally:
        bench.close()


def test_an_unplugged_device_takes_the_error_path(context: Context,
                                                   devices: dict[str, ProcessRig]) -> None:
    rig = devices['main']  # the last test to use it
    bench = Bench(context, rig, accel=1.0)
    try:
        bench.configure_and_activate()
        rig.wait(lambda r: r.steps_total > 200, WAIT_S, 'the cart moving', _spin(bench))
        rig.close()  # the process ends: its pty closes
        t0 = time.monotonic()
        bench.until(lambda: bench.bridge.finished.done(), 'the error path')
        assert time.monotonic() - t0 < 3.0  # a read error is at once; lost_after_s is 1 s
        assert bench.bridge.finished.result() is False
        assert bench.bridge.lifecycle == 'unconfigured' and bench.bridge.session is None
        assert bench.bridge.device_error is not None
        assert bench.bridge.device_error.startswith(f'the device on {rig.path} is lost')
        bench.until(lambda: (r := bench.loop.bridge_report()) is not None and r.level == 2,
                    'an ERROR report')
    finally:
        bench.close()


# The same bridge against both devices of the spec ---------------------------------------

@pytest.fixture(scope='module')
def firmware_harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C firmware's pty harness, built out of tree (``make -C firmware harness``)."""
    if shutil.which('make') is None or shutil.which('cc') is None:
        pytest.skip('no make or C compiler here to build firmware/harness')
    build = tmp_path_factory.mktemp('firmware')
    out = subprocess.run(['make', '-C', str(ROOT / 'firmware'), f'BUILD={build}', 'harness'],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f'the firmware harness does not build:\n{out.stderr[-2000:]}'
    return build / 'cip_harness'


class HarnessDevice:
    """The firmware harness on its pty (no trace: the session's STATEs say what it did)."""

    def __init__(self, binary: Path, *args: str) -> None:
        self.proc = subprocess.Popen([str(binary), *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True)
        assert self.proc.stdout is not None
        self.path = self.proc.stdout.readline().strip()
        assert self.path, 'the harness printed no path'

    def close(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.mark.parametrize('device', ['virtual_rig', 'firmware'])
def test_the_lifecycle_and_a_command_exchange_with_each_device(
        context: Context, tmp_path: Path, request: pytest.FixtureRequest, device: str) -> None:
    if device == 'firmware':
        rig: Any = HarnessDevice(request.getfixturevalue('firmware_harness'),
                                 '--pendulum', 'fixed', '--initial', '0,0,0,0')
    else:
        rig = start_rigs(tmp_path, {'rig': ['--initial', '0,0,0,0']})['rig']
    bench = Bench(context, rig, accel=2.0)
    try:
        bench.configure_and_activate()
        session = bench.bridge.session
        assert session is not None and session.identity is not None
        bench.until(lambda: session.counters['commands_applied'] >= 300, '300 applied commands')
        assert session.failure is None and session.counters['commands_refused'] == 0
        # The device's steps follow the host's totals: a tick behind (the actuation delay),
        # plus the commands in flight, at 2 m/s^2 from rest after 0.3 s (< 0.6 m/s, 48
        # steps a tick).
        state = session.state
        assert state is not None and state.mode == DeviceMode.ARMED
        host_total = bench.loop.driver.total_microsteps
        assert 0 <= host_total - state.steps_total < 48 * 30
        assert bench.bridge.trigger_deactivate() == SUCCESS
        assert not session.state.status & Status.OUTPUTS_ENABLED  # type: ignore[union-attr]
        assert session.state.rate_millisteps_s == 0  # type: ignore[union-attr]
        assert bench.bridge.trigger_cleanup() == SUCCESS and port_is_free(rig.path)
        report = bench.bridge.diagnostics.report() if bench.bridge.diagnostics else None
        assert report is not None and report.message.startswith('unconfigured')
    finally:
        bench.close()
        rig.close()
