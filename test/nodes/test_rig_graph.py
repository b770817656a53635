"""The rig path end to end in real time: the graph over a real pty against ``virtual_rig``.

Every test starts ``virtual_rig`` (with ``--trace``) and the graph as processes, each run
on its own pty and ROS_DOMAIN_ID, and judges what the device did from its trace: the
true state, the rate at every tick, the mode and the faults, on the device's own clock.
A probe node in the test process reads /diagnostics and calls the services.

Timing margins (the machine has two shared cores and runs other work):

- start-up waits up to ``START_S`` (imports take seconds on a loaded machine);
- the processes run at a raised priority when allowed (``rig_tools``);
- ``rig.command_timeout_s`` (the device's) and ``safety.command_timeout_s`` (the stepper
  driver's watchdog) are ``TIMEOUT_S`` = 0.1 s, not 20 ms: a process of a shared machine
  is paused for tens of milliseconds now and then, and a pause longer than the timeout
  stops the cart (as it must). The stop
  bounds below use the configured timeout, read from the device's own clock:
  last COMMAND's arrival + timeout + 1 tick + ceil(|rate| / decel) ticks (spec 6.5);
- the pendulum must stay within 0.3 rad (it starts at 0.124) and end within 0.03 rad;
- ``recorder.match_timeout_s`` is 1 s: a rig has no ``ground_truth/state``, and the
  recorder would otherwise wait 10 s for it before recording ``encoder/counts``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import math
from pathlib import Path
import signal
import subprocess
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from graph_tools import (
    call,
    LOCAL_DISCOVERY,
    note_retry,
    private_domain_id,
    ros_context,
    ros_env,
    spin_for,
    spin_until,
)
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
import numpy as np
import pytest
from rclpy.context import Context
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient
from rig_tools import (
    command_line,
    NO_REAL_TIME,
    ProcessRig,
    realtime_args,
    realtime_parameters,
    start_rigs,
)
from std_srvs.srv import Trigger

from cip_ros.analysis import analyze_run, load_run
from cip_ros.core.config import from_flat
from cip_ros.core.environ import set_for
from cip_ros.core.health import Health, HealthReport
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.scenarios import get_scenario
from cip_ros.core.scheduling import real_time_allowed
from cip_ros.device.checks import device_limits
from cip_ros.device.protocol import DeviceMode, Fault, Status
from cip_ros.device.trace import TraceRow
from cip_ros.graph.description import describe, GraphArguments, ros_arguments
from cip_ros.ros import conversions as conv
from cip_ros.testing.load import StandardLoad

ROOT = Path(__file__).resolve().parents[2]
PARAMS = str(ROOT / 'config' / 'cip_ros.yaml')
START_S = 90.0
TIMEOUT_S = 0.1
BALANCE_S = 6.0
COMMON = ['-p', f'rig.command_timeout_s:={TIMEOUT_S}',
          '-p', f'safety.command_timeout_s:={TIMEOUT_S}', '-p', 'diagnostics_period_s:=0.25']
DECEL = device_limits(from_flat({'rig.command_timeout_s': TIMEOUT_S})).decel_steps_s2


@pytest.fixture(autouse=True, scope='module')
def _local_discovery() -> Iterator[None]:
    """DDS discovery on this host only, for the test process and the graphs it starts."""
    with set_for(LOCAL_DISCOVERY):
        yield


class Probe(Node):
    """Reads /diagnostics; calls the services of the graph."""

    def __init__(self, context: Context) -> None:
        super().__init__('rig_probe', namespace='/cip', context=context)
        self.reports: list[HealthReport] = []
        self.create_subscription(DiagnosticArray, '/diagnostics',
                                 lambda m: self.reports.extend(conv.msg_to_health(m)), 100)
        self.executor_ = EventsExecutor(context=context)
        self.executor_.add_node(self)

    def report(self, status: str) -> HealthReport | None:
        """The newest status named ``status`` (e.g. 'rig_bridge: device')."""
        return next((r for r in reversed(self.reports) if r.name == status), None)

    def trigger(self, service: str, timeout_s: float = START_S) -> Trigger.Response:
        """Call a std_srvs/Trigger service once it is there."""
        client: Any = self.create_client(Trigger, service)
        assert spin_until(self.executor_, client.service_is_ready, timeout_s), service
        return call(self.executor_, client.call_async(Trigger.Request()), 10.0)

    def transition(self, node: str, transition: int) -> bool:
        """A lifecycle transition of ``node`` through its ~/change_state service."""
        client: Any = self.create_client(ChangeState, f'{node}/change_state')
        assert spin_until(self.executor_, client.service_is_ready, START_S), node
        request = ChangeState.Request()
        request.transition = Transition(id=transition)
        return bool(call(self.executor_, client.call_async(request), 30.0).success)

    def spin(self, seconds: float = 0.02) -> None:
        spin_for(self.executor_, seconds)

    def loop_connected(self) -> bool:
        """Each loop topic has its publisher and its subscriber (the bridge's aside)."""
        topics = ('joint_states', 'state_estimate', 'command', 'stepper/applied_acceleration',
                  'stepper/command')
        return all(self.count_publishers(f'/cip/{t}') >= 1 and
                   self.count_subscribers(f'/cip/{t}') >= 1 for t in topics) and \
            self.count_subscribers('/cip/encoder/counts') >= 1


@pytest.fixture
def probe_context() -> Iterator[tuple[Context, int]]:
    domain = private_domain_id()
    with ros_context(domain) as context:
        yield context, domain


def _start(executable: str, args: list[str], domain: int, log: Path) -> subprocess.Popen[bytes]:
    handle = log.open('wb')
    return subprocess.Popen([*command_line(executable), *args], env=ros_env(domain),
                            stdout=handle, stderr=subprocess.STDOUT)


def _stop(processes: list[subprocess.Popen[bytes]]) -> list[int | None]:
    for p in processes:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes: list[int | None] = []
    for p in processes:
        try:
            codes.append(p.wait(timeout=30))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            codes.append(None)
    return codes


def _released(rig: ProcessRig) -> TraceRow:
    """The tick where the hand let go: the first applied COMMAND."""
    return rig.wait(lambda r: bool(r.status & Status.COMMAND_APPLIED), START_S,
                    'the first applied COMMAND')


def _stop_bound_us(last_rx_us: int, rate: int, timeout_s: float) -> int:
    """Spec 6.5: rest no later than rx + timeout + 1 tick + ceil(|rate| / decel) ticks."""
    return last_rx_us + round(timeout_s * 1e6) + 1000 + 1000 * math.ceil(abs(rate) / DECEL)


def _stop_after(rows: list[TraceRow], t_us: int) -> TraceRow:
    return next(r for r in rows if r.t_us > t_us and r.rate_millisteps_s == 0 and
                not r.status & Status.OUTPUTS_ENABLED)


def _graph(rig: ProcessRig, domain: int, log: Path, *params: str,
           record: Path | None = None) -> subprocess.Popen[bytes]:
    flags = ['--record'] if record is not None else []
    extra = ['-p', f'recorder.bag_path:={record}', '-p', 'recorder.match_timeout_s:=1.0'] \
        if record is not None else []
    return _start('rig_graph', [*flags, '--ros-args', '--params-file', PARAMS, '-p',
                                f'rig.port:={rig.path}', *COMMON, *realtime_args(), *extra,
                                *params], domain, log)


# The composed graph -------------------------------------------------------------------

def starved(rows: list[TraceRow], start_us: int, end_us: int) -> str | None:
    """Why the host could not keep up, judged by the device (None if it kept up).

    Starved: a second of the window in which fewer than 85 % of the ticks applied a new
    command, or 20 ticks in a row without one: the host's processes were waiting for the
    CPU (the machine runs other work), not the loop misbehaving. The device holds the last
    step rate meanwhile, so each missed tick adds a sample of delay to the loop, and the
    swing of the pendulum grows with it.
    """
    window = [r for r in rows if start_us <= r.t_us <= end_us]
    applied = [r.status & Status.COMMAND_APPLIED != 0 for r in window]
    worst_share = min((sum(applied[k:k + 1000]) / len(applied[k:k + 1000])
                       for k in range(0, max(1, len(applied) - 999), 250)), default=1.0)
    gap = longest = 0
    for a in applied:
        gap = 0 if a else gap + 1
        longest = max(longest, gap)
    if worst_share < 0.85 or longest > 20:
        return (f'the host applied {worst_share:.0%} of the ticks in its worst second and '
                f'missed {longest} in a row: the machine was busy')
    return None


def retried(attempt: Callable[[Path], tuple[list[TraceRow], int, int]], check: Callable[[],
            None], tmp_path: Path) -> None:
    """One run checked; once more (reported by conftest) if it failed while starved."""
    for n in (1, 2):
        rows, start_us, end_us = attempt(tmp_path / f'run{n}')
        try:
            check()
            return
        except AssertionError as err:
            reason = starved(rows, start_us, end_us)
            if reason is not None and n == 2 and not realtime_parameters():
                pytest.xfail(f'{reason}: {NO_REAL_TIME}')
            if reason is None or n == 2:
                raise
            note_retry(f'{reason} ({" ".join(str(err).split())[:120]})')


@pytest.mark.parametrize('controller', ['ilqr', 'smc'])
def test_the_composed_rig_graph_balances_and_records(
        tmp_path: Path, probe_context: tuple[Context, int], controller: str) -> None:
    """Balance from the paper's initial state with the recorder; the bag reads.

    One run in order: start, balance, stop, read the bag back, and hold the trajectory
    against the offline loop with the rig's one sample of actuation delay.
    """
    context, domain = probe_context
    run: dict[str, Any] = {}

    def attempt(folder: Path) -> tuple[list[TraceRow], int, int]:
        folder.mkdir()
        rig = start_rigs(folder, {'rig': ['--hold']})['rig']
        run['bag'] = folder / 'bag'
        graph = _graph(rig, domain, folder / 'rig_graph.log',
                       '-p', f'controller_type:={controller}', record=run['bag'])
        probe = Probe(context)
        try:
            run['start'] = start = _released(rig)
            run['end'] = rig.wait(lambda r: r.t_us >= start.t_us + BALANCE_S * 1e6,
                                  BALANCE_S + 30.0, 'several seconds of balance', probe.spin)
            run['report'] = probe.report('rig_bridge: device')
        finally:
            run['codes'] = _stop([graph])
            rig.read()
            rig.close()
            probe.destroy_node()
        run['rows'] = rig.rows
        return rig.rows, start.t_us, run['end'].t_us

    def check() -> None:
        start, end, report = run['start'], run['end'], run['report']
        assert report is not None and report.hardware_id.startswith('cip-virtual-rig')
        assert report.level in (Health.OK, Health.WARN), report.message
        window = [r for r in run['rows'] if start.t_us <= r.t_us <= end.t_us]
        assert all(r.mode == DeviceMode.ARMED for r in window)  # never timed out or faulted
        # A command that misses its tick is applied at the next (the device holds the rate
        # meanwhile): benchmarks/bench_rig.py measures how many; this checks the flow.
        applied = sum(1 for r in window if r.status & Status.COMMAND_APPLIED) / len(window)
        assert applied > 0.5, f'commands applied at {applied:.1%} of the ticks'
        theta = np.array([r.theta_rad for r in window])
        x = np.array([r.x_m for r in window])
        swing = [round(float(np.abs(theta[k:k + 1000]).max()), 4)
                 for k in range(0, len(theta), 1000)]
        assert np.abs(theta).max() < 0.3 and np.abs(theta[-1000:]).max() < 0.03, \
            f'|theta| max per second {swing} rad, {applied:.1%} of the ticks applied'
        assert np.abs(x).max() < 0.45  # inside the soft limits
        # The offline loop of the same controller, with the rig's one sample of delay.
        config = from_flat({'controller_type': controller,
                            'effects.actuation_delay_samples': 1})
        reference = run_closed_loop(config, get_scenario('stabilization'),
                                    duration_s=BALANCE_S)
        ref_peak = np.abs(reference.true_state[:, 0]).max()
        assert abs(np.abs(x).max() - ref_peak) < 0.25 * ref_peak + 0.01
        # SIGINT: the bridge deactivated (a DISARM: the outputs off without a timeout),
        # and the bag is complete.
        assert run['codes'] == [0]
        assert not _stop_after(run['rows'], end.t_us).faults & Fault.COMMAND_TIMEOUT
        analysis = analyze_run(load_run(run['bag']))
        assert analysis.encoder_samples > 0.8 * BALANCE_S * 1000
        assert analysis.end_to_end is not None  # wall-clock stamps: latencies mean something

    retried(attempt, check, tmp_path)


@pytest.mark.skipif(not real_time_allowed(), reason=NO_REAL_TIME)
def test_the_rig_graph_balances_beside_the_standard_load(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    """A lab's busy PC: with its real-time set-up the graph keeps the device armed.

    Beside the loop, the standard load (cip_ros.testing.load): a busy process per core, a
    disk writer and memory churn. The pendulum stays up and the device never times out.
    """
    context, domain = probe_context
    with StandardLoad(tmp_path / 'load') as load:
        rig = start_rigs(tmp_path, {'rig': ['--hold']})['rig']
        graph = _graph(rig, domain, tmp_path / 'rig_graph.log')
        probe = Probe(context)
        try:
            start = _released(rig)
            end = rig.wait(lambda r: r.t_us >= start.t_us + BALANCE_S * 1e6,
                           BALANCE_S + 60.0, 'several seconds of balance', probe.spin)
            load.check()
        finally:
            codes = _stop([graph])
            rig.read()
            rig.close()
            probe.destroy_node()
    window = [r for r in rig.rows if start.t_us <= r.t_us <= end.t_us]
    applied = sum(1 for r in window if r.status & Status.COMMAND_APPLIED) / len(window)
    theta = np.array([r.theta_rad for r in window])
    print(f'\nbeside the standard load: {applied:.1%} of {len(window)} ticks applied, '
          f'|theta| max {np.abs(theta).max():.3f} rad, last second '
          f'{np.abs(theta[-1000:]).max():.4f} rad')
    assert all(r.mode == DeviceMode.ARMED for r in window)  # no device timeout
    # The share itself is benchmarks/bench_load.py's (91-96 % here beside the load); a
    # suite that runs beside other work as well gets less, and the loop holds.
    assert applied > 0.5, f'commands applied at {applied:.1%} of the ticks'
    assert np.abs(theta).max() < 0.3 and np.abs(theta[-1000:]).max() < 0.03
    assert codes == [0]


def test_the_composed_graph_stops_on_a_wrong_cart_sign(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    context, domain = probe_context
    rig = start_rigs(tmp_path, {'rig': ['--hold']})['rig']
    log = tmp_path / 'rig_graph.log'
    graph = _graph(rig, domain, log, '-p', 'encoder.cart_sign:=-1.0')
    try:
        start = _released(rig)
        assert graph.wait(timeout=START_S) == 2  # the bridge's error path ends the run
    finally:
        _stop([graph])
        rig.read()
        rig.close()
    text = log.read_text()
    assert 'encoder.cart_sign is wrong' in text and 'unconfigured after a device error' in text
    stop = _stop_after(rig.rows, start.t_us)
    moved = max(abs(r.x_m - start.x_m) for r in rig.rows if r.t_us >= start.t_us)
    # rig.direction_check_m = 5 mm of steps, then the DISARM's ramp at the deceleration
    # limit from at most 1 m/s (24 mm): the cart never ran away.
    assert moved < 0.005 + 0.03, moved
    assert stop.mode == DeviceMode.DISARMED


def test_noise_on_the_link_is_counted_and_an_unplug_ends_the_run(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    context, domain = probe_context
    rig = start_rigs(tmp_path, {'rig': [
        '--hold', '--seed', '3', '--corrupt', '2e-4', '--corrupt-rx', '2e-4', '--drop', '0.005',
        '--drop-rx', '0.005']})['rig']
    log = tmp_path / 'rig_graph.log'
    graph = _graph(rig, domain, log)
    probe = Probe(context)
    try:
        start = _released(rig)
        end = rig.wait(lambda r: r.t_us >= start.t_us + 4e6, 40.0, '4 s with noise',
                       probe.spin)
        report = probe.report('rig_bridge: device')
        assert report is not None
        values = dict(report.values)
        # Unplugged: the device's loop ends and its pty closes, the path of
        # ``--disconnect-after`` (whose time counts from the device's start, not from the
        # graph's, which takes a varying time to start here).
        rig.signal(signal.SIGTERM)
        t_unplug = time.monotonic()
        code = graph.wait(timeout=30)
        waited = time.monotonic() - t_unplug
    finally:
        _stop([graph])
        rig.read()
        rig.close()
    window = [r for r in rig.rows if start.t_us <= r.t_us <= end.t_us]
    assert max(abs(r.theta_rad) for r in window) < 0.3  # balanced through the noise
    # Corrupted and lost frames were counted on both sides, and none moved the cart
    # beyond a limit: the device never clamped a rate, nor saw a stale command.
    assert int(values['crc_errors']) + int(values['framing_errors']) > 0
    assert int(values['seq_gaps']) > 0 and int(values['rx_errors']) > 0
    assert not any(r.status & (Status.RATE_LIMITED | Status.DIRECTION_BLOCKED) for r in window)
    assert code == 2 and waited < 10.0
    assert 'is lost' in log.read_text()


def test_killing_the_host_at_speed_leaves_the_stop_to_the_device(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    _, domain = probe_context
    rig = start_rigs(tmp_path, {'rig': ['--hold']})['rig']
    graph = _graph(rig, domain, tmp_path / 'rig_graph.log')
    try:
        _released(rig)
        fast = rig.wait(lambda r: r.mode == DeviceMode.ARMED and
                        abs(r.rate_millisteps_s) >= 8_000_000, 20.0, 'the cart at 0.1 m/s')
        graph.kill()  # SIGKILL: the bridge cannot DISARM
        graph.wait()
        killed = rig.last()
        stop = rig.wait(lambda r: r.t_us > killed.t_us and r.rate_millisteps_s == 0, 10.0,
                        'the device stopping the cart')
    finally:
        rig.read()
        rig.close()
    last = [r for r in rig.rows if r.t_us < stop.t_us and r.status & Status.COMMAND_APPLIED][-1]
    assert last.t_us >= fast.t_us
    moving = max(abs(r.rate_millisteps_s) for r in rig.rows if last.t_us <= r.t_us < stop.t_us)
    assert stop.faults & Fault.COMMAND_TIMEOUT and stop.mode == DeviceMode.DISARMED
    assert stop.t_us <= _stop_bound_us(last.command_rx_us, moving, TIMEOUT_S)


def _spin_for(probe: Probe, status: str, wanted: Callable[[Health], bool],
              timeout_s: float = 10.0) -> HealthReport:
    """The newest report of ``status`` once its level is ``wanted``."""
    spin_until(probe.executor_, lambda: (r := probe.report(status)) is not None and
               wanted(r.level), timeout_s)
    report = probe.report(status)
    assert report is not None and wanted(report.level), (status, report)
    return report


def test_a_host_pause_stops_the_loop_as_a_whole_until_the_operator_arms_it_again(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    """The host paused for 50 ms (SIGSTOP) with the device's 20 ms command timeout.

    The device ramps the cart to rest on its own; the bridge says so on ``device/armed``:
    the controller trips with that reason, the stepper driver holds at the device's
    standstill instead of integrating a motion that is not happening, and each says ERROR.
    Nothing drives the cart until the operator arms the controller again (from a safe
    state: the hand sets the pendulum up), then the first command re-arms the device from
    rest and the loop balances.
    """
    context, domain = probe_context
    rig = start_rigs(tmp_path, {'rig': ['--hang', '--initial', '0.036,0,0.05,0']})['rig']
    graph = _graph(rig, domain, tmp_path / 'rig_graph.log', '-p', 'safety.arm_on_start:=false',
                   '-p', 'rig.command_timeout_s:=0.02')
    probe = Probe(context)
    try:
        assert spin_until(probe.executor_, probe.loop_connected, START_S), 'the loop'
        rig.signal(signal.SIGUSR1)  # the hand lifts the pendulum to 0.05 rad and holds it
        rig.wait(lambda r: abs(r.theta_rad - 0.05) < 1e-9, 10.0, 'the lift', probe.spin)
        assert _arm_when_settled(probe).success
        start = _released(rig)
        rig.wait(lambda r: r.t_us > start.t_us + 2e6, 30.0, 'two seconds of balance',
                 probe.spin)
        graph.send_signal(signal.SIGSTOP)
        time.sleep(0.05)
        graph.send_signal(signal.SIGCONT)
        stop = rig.wait(lambda r: bool(r.faults & Fault.COMMAND_TIMEOUT) and
                        r.mode == DeviceMode.DISARMED, 10.0, 'the device stopping the cart',
                        probe.spin)
        controller, stepper, bridge = (
            _spin_for(probe, status, lambda level: level is Health.ERROR)
            for status in ('controller: balance', 'stepper_driver: pulses', 'rig_bridge: device'))
        probe.spin(1.0)
        stopped = [r for r in rig.read() if r.t_us > stop.t_us]
        rig.signal(signal.SIGUSR1)  # the hand sets the pendulum up again and holds it
        armed = _arm_when_settled(probe)
        again = rig.wait(lambda r: bool(r.status & Status.COMMAND_APPLIED), 30.0,
                         'a command after the new arm', probe.spin)
        end = rig.wait(lambda r: r.t_us > again.t_us + 3e6, 30.0, 'three seconds of balance',
                       probe.spin)
        resumed = _spin_for(probe, 'rig_bridge: device', lambda level: level < Health.ERROR)
    finally:
        codes = _stop([graph])
        rig.read()
        rig.close()
        probe.destroy_node()
    assert 'device stopped following the stepper commands' in controller.message
    assert 'following no command' in stepper.message and \
        'device/armed' in stepper.message
    assert 'does not follow the loop' in bridge.message
    assert int(bridge.value('device_timeouts')) >= 1
    # Stopped as a whole: the device was not driven again until the operator armed.
    assert stopped and not any(r.status & Status.COMMAND_APPLIED or r.mode == DeviceMode.ARMED
                               for r in stopped)
    assert armed.success, armed.message
    window = [r for r in rig.rows if again.t_us <= r.t_us <= end.t_us]
    assert all(r.mode == DeviceMode.ARMED for r in window)
    assert max(abs(r.theta_rad) for r in window) < 0.3
    assert int(resumed.value('rearms')) >= 1
    assert codes == [0]
    assert 'lost steps' not in (tmp_path / 'rig_graph.log').read_text()


# The launch layout: the bridge and the four loop nodes as processes ---------------------

def _arm_when_settled(probe: Probe) -> Trigger.Response:
    """Call the controller's ``~/arm`` until the estimate of the lifted pendulum allows it.

    Lifted from hanging, the Kalman estimate (linearised upright) takes about a second to
    follow, and between processes the first estimates may reach the controller later
    still; it refuses with the reason until then (up to 15 s here).
    """
    probe.spin(1.5)
    for _ in range(150):
        armed = probe.trigger('/cip/controller/arm')
        if armed.success or not armed.message.startswith('cannot arm:'):
            break
        probe.spin(0.1)
    return armed


def test_the_processes_catch_the_pendulum_and_the_device_ramps_when_the_commands_stop(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    """The launch layout: five processes; the stepper driver killed at speed.

    One run in order: the processes as the launch file starts them (graph/description),
    the bridge's lifecycle driven through its services, the pendulum lifted by the hand
    to 0.05 rad, the controller armed through its service, the catch, and the stepper
    driver killed while the cart is fast. Arming on start needs the controller's first
    estimate within a second of the pendulum being held (later, the Kalman estimate of a
    held pendulum drifts past ``safety.arm_rate_rad_s``); between processes that match
    slowly on a loaded machine it may come seconds late, so the arm is asked for. (Five
    processes answer about half of the samples within the tick under load: they catch
    the pendulum, and keep it up for seconds only on a quiet machine; the composed graph
    is the layout for a small machine, as in simulation.)
    """
    context, domain = probe_context
    rig = start_rigs(tmp_path, {'rig': ['--hang', '--initial', '0.036,0,0.05,0']})['rig']
    args = GraphArguments(sim=False, params_file=PARAMS,
                          extra={'rig.port': rig.path, 'rig.command_timeout_s': TIMEOUT_S,
                                 'safety.command_timeout_s': TIMEOUT_S,
                                 **realtime_parameters(),
                                 'safety.arm_on_start': False, 'diagnostics_period_s': 0.25})
    processes = {n.name: _start(n.executable, ros_arguments(n, args), domain,
                                tmp_path / f'{n.name}.log') for n in describe(args)}
    probe = Probe(context)
    try:
        assert spin_until(probe.executor_, probe.loop_connected, START_S), 'the loop'
        assert probe.transition('/cip/rig_bridge', Transition.TRANSITION_CONFIGURE)
        assert probe.transition('/cip/rig_bridge', Transition.TRANSITION_ACTIVATE)
        rig.signal(signal.SIGUSR1)  # the hand lifts the pendulum to 0.05 rad and holds it
        rig.wait(lambda r: abs(r.theta_rad - 0.05) < 1e-9, 10.0, 'the lift', probe.spin)
        armed = _arm_when_settled(probe)
        assert armed.success, armed.message
        start = _released(rig)
        fast = rig.wait(lambda r: r.mode == DeviceMode.ARMED and
                        abs(r.rate_millisteps_s) >= 8_000_000, 20.0, 'the cart at 0.1 m/s',
                        probe.spin)
        processes['stepper_driver'].kill()
        processes['stepper_driver'].wait()
        killed = rig.last()
        stop = rig.wait(lambda r: r.t_us > killed.t_us and r.rate_millisteps_s == 0, 10.0,
                        'the device ramp', probe.spin)
        spin_until(probe.executor_, lambda: (r := probe.report('rig_bridge: device')) is not
                   None and dict(r.values).get('device_timeouts', '0') != '0', 5.0)
        report = probe.report('rig_bridge: device')
    finally:
        codes = _stop(list(processes.values()))
        rig.read()
        rig.close()
    caught = [r for r in rig.rows if start.t_us <= r.t_us <= fast.t_us]
    assert sum(1 for r in caught if r.status & Status.COMMAND_APPLIED) > 0.1 * len(caught)
    assert fast.theta_rad < start.theta_rad  # the catch: the cart runs under the tip
    last = [r for r in rig.rows if r.t_us < stop.t_us and r.status & Status.COMMAND_APPLIED][-1]
    assert last.t_us >= fast.t_us
    moving = max(abs(r.rate_millisteps_s) for r in rig.rows if last.t_us <= r.t_us < stop.t_us)
    assert moving >= 8_000_000
    assert stop.faults & Fault.COMMAND_TIMEOUT and stop.mode == DeviceMode.DISARMED
    assert stop.t_us <= _stop_bound_us(last.command_rx_us, moving, TIMEOUT_S)
    ramp = [r for r in rig.rows if last.t_us < r.t_us <= stop.t_us and
            r.mode == DeviceMode.RAMPING]
    assert ramp and all(abs(a.rate_millisteps_s) - abs(b.rate_millisteps_s) <= DECEL
                        for a, b in zip(ramp, ramp[1:], strict=False))
    assert report is not None and int(report.value('device_timeouts')) >= 1
    assert codes[0] == 0  # the bridge deactivated on SIGINT


# Calibration --------------------------------------------------------------------------

def test_an_encoder_zeroed_hanging_balances_after_the_calibration(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    """The documented procedure (docs/rig.md): zero hanging, zero the cart, lift, arm.

    The hand lifts the pendulum to 0.05 rad and holds it: held still at a larger angle,
    the Kalman estimate of theta_dot stays off 0 (a clamp is no part of its model), past
    the arming limit ``safety.arm_rate_rad_s``.
    """
    context, domain = probe_context
    run: dict[str, Any] = {}

    def until_samples(probe: Probe, service: str) -> Trigger.Response:
        for _ in range(300):  # the services refuse until 0.5 s of still samples have come
            reply = probe.trigger(service)
            if reply.success or not ('no encoder sample' in reply.message or
                                     'of samples so far' in reply.message):
                return reply
            probe.spin(0.1)
        return reply

    def attempt(folder: Path) -> tuple[list[TraceRow], int, int]:
        folder.mkdir()
        rig = start_rigs(folder, {'rig': ['--hang', '--pendulum-zeroed-hanging', '--initial',
                                          '0.036,0,0.05,0', '--cart-count-offset',
                                          '5000']})['rig']
        graph = _graph(rig, domain, folder / 'rig_graph.log', '-p',
                       'safety.arm_on_start:=false')
        probe = Probe(context)
        try:
            run['zeroed'] = until_samples(probe, '/cip/encoder_driver/zero_pendulum_hanging')
            assert run['zeroed'].success, run['zeroed'].message
            run['cart'] = probe.trigger('/cip/encoder_driver/zero_cart')
            params = AsyncParameterClient(probe, '/cip/encoder_driver')
            run['params'] = call(probe.executor_, params.get_parameters(
                ['encoder.pendulum_upright_counts', 'encoder.cart_zero_counts']), 10.0)
            rig.signal(signal.SIGUSR1)  # the hand lifts the pendulum to 0.05 rad, holds it
            rig.wait(lambda r: abs(r.theta_rad - 0.05) < 1e-9, 10.0, 'the lift', probe.spin)
            run['armed'] = armed = _arm_when_settled(probe)
            assert armed.success, armed.message
            run['start'] = start = _released(rig)
            run['end'] = rig.wait(lambda r: r.t_us >= start.t_us + 6e6, 30.0,
                                  '6 s of balance', probe.spin)
        finally:
            _stop([graph])
            rig.read()
            rig.close()
            probe.destroy_node()
        run['rows'] = rig.rows
        return rig.rows, start.t_us, run['end'].t_us

    def check() -> None:
        assert 'encoder.pendulum_upright_counts = 512' in run['zeroed'].message
        # The cart stands at 0.036 m: 2880 counts of the simulated encoder, plus its
        # power-on offset.
        cart = run['cart']
        assert cart.success and 'encoder.cart_zero_counts = 7880' in cart.message, cart.message
        assert [v.double_value for v in run['params'].values] == [512.0, 7880.0]
        window = [r for r in run['rows'] if run['start'].t_us <= r.t_us <= run['end'].t_us]
        worst = max(abs(r.theta_rad) for r in window)
        assert worst < 0.3 and abs(window[-1].theta_rad) < 0.03, worst
        # The controller holds x = 0 of the new calibration: the cart's true 0.036 m (the
        # raw counts' zero, were the cart not zeroed, lies at -0.0625 m).
        tail = [r.x_m for r in window[-2000:]]
        mean = sum(tail) / len(tail)
        assert abs(mean - 0.036) < 0.04, mean

    retried(attempt, check, tmp_path)


# A device reset and the command line -------------------------------------------------

def test_a_device_reset_leaves_the_bridge_inactive_and_the_graph_running(
        tmp_path: Path, probe_context: tuple[Context, int]) -> None:
    """Spec 7.4: the loop stops, the handshake runs again, arming is the operator's act."""
    context, domain = probe_context
    rig = start_rigs(tmp_path, {'rig': ['--hold']})['rig']
    log = tmp_path / 'rig_graph.log'
    graph = _graph(rig, domain, log)
    probe = Probe(context)
    try:
        start = _released(rig)
        rig.wait(lambda r: r.t_us >= start.t_us + 1e6, 20.0, 'a second of balance', probe.spin)
        rig.signal(signal.SIGUSR2)  # the device's watchdog resets it
        booted = rig.wait(lambda r: r.faults == Fault.POWER_ON and r.mode ==
                          DeviceMode.DISARMED, 10.0, 'the device booted again', probe.spin)
        configured = rig.wait(lambda r: bool(r.status & Status.CONFIGURED), 10.0,
                              'the handshake after the reset', probe.spin)

        def reported() -> bool:
            report = probe.report('rig_bridge: device')
            return report is not None and 'reset' in report.message and \
                report.value('lifecycle_state') == 'inactive'
        assert spin_until(probe.executor_, reported, 10.0), probe.report('rig_bridge: device')
        report = probe.report('rig_bridge: device')
        assert report is not None and report.level == Health.WARN, report
        assert int(report.value('device_resets')) == 1
        probe.spin(1.0)
        rig.read()
        assert graph.poll() is None  # the graph runs on: a reset is not an error
        after = [r for r in rig.rows if r.t_us >= booted.t_us and r.tick >= booted.tick]
        assert not any(r.status & Status.OUTPUTS_ENABLED for r in after)  # nobody armed it
        assert configured.tick >= booted.tick
        # The operator arms again.
        assert probe.transition('/cip/rig_bridge', Transition.TRANSITION_ACTIVATE)
        rig.wait(lambda r: bool(r.status & Status.OUTPUTS_ENABLED), 10.0, 'ARMED again',
                 probe.spin)
    finally:
        codes = _stop([graph])
        rig.read()
        rig.close()
        probe.destroy_node()
    text = log.read_text()
    assert 'handshake again after the device reset' in text
    assert 'unconfigured after a device error' not in text
    assert codes == [0]


@pytest.mark.parametrize('executable', ['rig_graph', 'sim_graph'])
def test_help_prints_the_usage_and_starts_nothing(executable: str) -> None:
    done = subprocess.run([*command_line(executable), '--help'], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f'usage: {executable} [-h] [--record]'), done.stdout
    assert '--ros-args' in done.stdout and '[INFO]' not in done.stdout + done.stderr
