"""The simulated rig, ROS-free: pulse generator, cycle accounting, pacing, input bounds."""

from __future__ import annotations

import dataclasses
import math

import pytest

from cip_ros.core.config import Config, from_flat
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.records import PlantState
from cip_ros.core.scenarios import get_scenario
from cip_ros.sim.cycles import CycleCounter
from cip_ros.sim.pacing import (
    HOLD_PERIOD_NS,
    HoldGate,
    LockstepPacer,
    RecorderGate,
    TickMeter,
)
from cip_ros.sim.pulse_generator import PulseGenerator
from cip_ros.sim.rig import SimulatedRig

DT = 0.001
STEPS_PER_M = 80000.0


def _generator(timeout_s: float = 0.05) -> PulseGenerator:
    return PulseGenerator(DT, STEPS_PER_M, 20.0, timeout_s)


def test_pulse_generator_holds_the_rate_until_the_timeout_then_ramps_at_a_max() -> None:
    gen = _generator(0.05)
    rate = 0.2 * STEPS_PER_M  # 0.2 m/s
    gen.apply(rate, 1000)
    # 50 silent samples: the 50th is the first at least 0.05 s after the last command.
    events = [gen.idle() for _ in range(49)]
    assert all(e == () for e in events) and gen.rate_hz == rate
    assert gen.total_microsteps == 1000 + 49 * 16  # 16 microsteps a sample at 0.2 m/s
    assert gen.idle() == ('ramp',)
    assert gen.velocity_m_s == pytest.approx(0.2 - 20.0 * DT)
    speeds = []
    while gen.rate_hz != 0.0:
        events = gen.idle()
        speeds.append(gen.velocity_m_s)
    # 0.2 m/s at 20 m/s^2 is 10 samples of 0.02 m/s (one more where rounding leaves a
    # remainder below 1e-15 m/s): the ramp ends at standstill.
    assert events == ('stopped',)
    assert gen.ramp_samples in (10, 11)
    steps = [a - b for a, b in zip([0.18, *speeds], speeds, strict=False)]
    assert all(s == pytest.approx(0.02, abs=1e-12) for s in steps[:9])


def test_a_command_ends_the_ramp_and_restarts_the_count() -> None:
    gen = _generator(0.01)
    gen.apply(8000.0, 0)
    for _ in range(12):
        gen.idle()
    assert gen.ramp_samples == 3
    gen.apply(8000.0, 500)
    assert (gen.rate_hz, gen.total_microsteps, gen.silent_samples) == (8000.0, 500, 0)
    for _ in range(9):
        assert gen.idle() == ()
    assert gen.rate_hz == 8000.0


def test_a_slow_cart_ramps_and_stops_in_one_sample() -> None:
    gen = _generator(0.002)
    gen.apply(0.01 * STEPS_PER_M, 0)  # 0.01 m/s < a_max dt = 0.02 m/s
    assert gen.idle() == ()
    assert gen.idle() == ('ramp', 'stopped')
    assert gen.rate_hz == 0.0


def test_without_a_timeout_the_rate_is_kept_for_ever() -> None:
    gen = _generator(0.0)
    gen.apply(-4000.0, 0)
    for _ in range(10000):
        assert gen.idle() == ()
    assert gen.rate_hz == -4000.0 and gen.total_microsteps == -40000


def test_a_timeout_ramp_disarms_the_generator_until_a_command_from_rest() -> None:
    gen = _generator(0.01)
    gen.apply(0.2 * STEPS_PER_M, 0)
    events = [e for _ in range(12) for e in gen.idle()]
    assert events == ['ramp'] and not gen.armed
    assert 'ramping the cart to a stop' in (gen.refusal(0.0) or '')
    while gen.rate_hz != 0.0:
        gen.idle()
    assert 'the loop is told first' in (gen.refusal(0.0) or '')
    while gen.disarmed_samples < 100:  # TELL_S = 0.1 s after the ramp began
        gen.idle()
    # One sample of a_max from rest is 20 m/s^2 x 1 ms = 0.02 m/s: 1600 microsteps/s.
    assert 'armed again only from rest' in (gen.refusal(1601.0) or '')
    assert gen.refusal(-1600.0) is None
    assert gen.apply(-1600.0, 7) is True and gen.armed and gen.rearms == 1
    assert gen.apply(-3200.0, 5) is False and gen.refusal(1e6) is None


def test_a_standing_cart_whose_commands_stop_is_not_ramped_and_stays_armed() -> None:
    gen = _generator(0.01)
    gen.apply(0.0, 40)
    assert all(gen.idle() == () for _ in range(100))
    assert gen.armed and gen.ramp_samples == 0


def test_a_rearmed_rig_takes_the_loops_total_as_a_new_reference_without_a_jump() -> None:
    rig = _rig(**{'mode': 'realtime', 'safety.pulse_timeout_s': 0.005})
    rate = 0.2 * STEPS_PER_M
    for k in range(1, 21):
        rig.check_command(rate, k * 16)
        rig.apply(rate, k * 16)
    while rig.pulses.armed or rig.pulses.disarmed_samples < 100:
        rig.coast()
    standing = rig.plant.total_microsteps
    # The loop's own integration went on while the cart stopped: its total is elsewhere.
    loop_total = 20 * 16 + 10_000
    with pytest.raises(MessageError, match='armed again only from rest'):
        rig.check_command(rate, loop_total)
    rig.check_command(0.0, loop_total)  # from rest: no reach check, a new reference
    assert rig.apply(0.0, loop_total) is True
    assert rig.plant.total_microsteps == standing  # the cart did not jump
    rig.check_command(1600.0, loop_total + 2)
    rig.apply(1600.0, loop_total + 2)
    assert rig.plant.total_microsteps == standing + 2
    with pytest.raises(MessageError, match='microsteps from the cart'):
        rig.check_command(1600.0, loop_total + 10_000)


def test_pulse_generator_rejects_a_bad_setup() -> None:
    with pytest.raises(ConfigError, match='timeout = -1'):
        PulseGenerator(DT, STEPS_PER_M, 20.0, -1.0)


def test_cycles_are_in_time_late_superseded_missed_or_unsolicited() -> None:
    cycles = CycleCounter(memory=4)
    for stamp in (10, 20, 30):
        cycles.sample(stamp)
    assert cycles.reply_arrived(30, 30 + 400_000)        # in time, 0.4 ms
    assert cycles.reply_arrived(20, 30 + 1_200_000)      # late
    assert not cycles.reply_arrived(999, 5_000)          # answers no sample
    cycles.cycle(30, 30, received=1)
    cycles.cycle(20, 30, received=3)                     # two overtaken before the tick
    cycles.cycle(None, 30, received=0)
    cycles.cycle(999, 30, received=1)
    st = cycles.statistics()
    assert (st['applied'], st['in_time'], st['late'], st['missed'], st['superseded'],
            st['unsolicited'], st['cycles']) == (2, 1, 1, 2, 2, 1, 4)
    assert st['applied_fraction'] == 0.5
    # Nearest rank of [0.4, 1.2] ms: the median is the smaller, the p99 the larger.
    assert st['latency_median_ms'] == pytest.approx(0.4)
    assert st['latency_p99_ms'] == pytest.approx(1.2)
    assert cycles.window() == (2, 4) and cycles.window() == (0, 0)


def test_gaps_are_missed_cycles_in_a_row_counted_once_at_each_length() -> None:
    cycles = CycleCounter(memory=4)
    pattern = [1] * 3 + [0] * 4 + [1] + [0] * 5 + [1] + [0] * 22 + [1]  # 4, 5 and 22 missed
    for k, applied in enumerate(pattern):
        cycles.sample(k)
        cycles.cycle(k if applied else None, k, received=applied)
    cycles.cycle(999, 0, received=1)  # a command that answers no sample: missed, too
    st = cycles.statistics()
    assert (st['longest_gap'], st['gaps_5'], st['gaps_20']) == (22, 2, 1)
    assert st['missed'] == 4 + 5 + 22 + 1
    assert 'longest gap 22 cycles, 2 of >= 5, 1 of >= 20' in cycles.summary(36, True, 0)


def test_the_largest_latency_is_kept() -> None:
    cycles = CycleCounter(memory=4)
    assert math.isnan(cycles.statistics()['latency_max_ms'])
    for stamp, latency_ns in ((10, 300_000), (20, 7_250_000), (30, 400_000)):
        cycles.sample(stamp)
        cycles.reply_arrived(stamp, stamp + latency_ns)
    assert cycles.statistics()['latency_max_ms'] == pytest.approx(7.25)


def test_cycles_forget_samples_beyond_their_memory() -> None:
    cycles = CycleCounter(memory=3)
    for stamp in range(1, 6):
        cycles.sample(stamp)
    assert not cycles.is_reply(2) and cycles.is_reply(3) and cycles.is_reply(5)


def test_latency_statistics_stay_bounded_for_hours_of_replies() -> None:
    cycles = CycleCounter(memory=10)
    before = cycles.latency.counts.nbytes
    for k in range(200_000):
        cycles.sample(k)
        cycles.reply_arrived(k, k + 250_000 + (k % 100) * 1000)
    assert cycles.latency.counts.nbytes == before
    assert cycles.statistics()['latency_median_ms'] == pytest.approx(0.299)


def test_tick_meter_pauses_longest_intervals_and_overruns() -> None:
    meter = TickMeter(1_000_000)
    for now in (0, 1_000_000, 2_000_000, 2_900_000, 7_900_000, 8_900_000):
        meter.tick(now)
    assert meter.longest_ns == 5_000_000
    assert meter.paused_ns == 4_000_000          # one interval over two periods, less one
    assert meter.window() == 5.0 and meter.window() == 0.0
    assert not meter.overrun(1_250_000, 0)       # a quarter period late is still in time
    assert meter.overrun(1_250_001, 0) and meter.overruns == 1


def test_lockstep_resends_then_declares_a_stall_once_the_loop_has_run() -> None:
    pacer = LockstepPacer(resend_timeout_s=0.25, stall_timeout_s=1.0)
    pacer.sent(0)
    assert pacer.due(200_000_000, loop_has_run=False) is None
    assert pacer.due(260_000_000, loop_has_run=False) == 'resend'
    pacer.sent(260_000_000, resend=True)
    assert pacer.waited_s(900_000_000) == pytest.approx(0.9)
    # Before the loop has run a silence is a slow start, never a stall.
    assert pacer.due(5_000_000_000, loop_has_run=False) == 'resend'
    assert pacer.due(5_000_000_000, loop_has_run=True) == 'stall'
    assert pacer.resent == 2


def test_the_hold_gate_sends_a_held_sample_per_period_until_one_is_answered() -> None:
    gate = HoldGate(enabled=True)
    assert gate.due(0) and not gate.due(HOLD_PERIOD_NS - 1) and gate.due(HOLD_PERIOD_NS)
    assert gate.held == 2 and not gate.open
    gate.answered = True
    assert gate.open and HoldGate(enabled=False).open


def _rig(**values: object) -> SimulatedRig:
    config = from_flat(values) if values else Config()
    scenario = dataclasses.replace(get_scenario('stabilization'),
                                   initial_state=PlantState(0.0, 0.0, 0.1, 0.0))
    return SimulatedRig(config, scenario)


def test_the_rig_moves_by_the_commanded_microsteps() -> None:
    rig = _rig()
    rig.check_command(8000.0, 8)
    rig.apply(8000.0, 8)
    assert rig.state.cart_position_m == pytest.approx(8 / STEPS_PER_M, abs=1e-15)
    assert rig.counts().cart_counts == 8
    assert rig.coast() == () and rig.plant.total_microsteps == 16


@pytest.mark.parametrize(('rate', 'total', 'message'), [
    (0.0, 10**9, 'microsteps from the cart'),          # a teleport: 12 km in one sample
    (80000.0 * 1.01, 81, 'beyond the limit'),         # over v_max
    (-1e12, 0, 'beyond the limit'),
])
def test_the_rig_refuses_commands_the_cart_cannot_follow(rate: float, total: int,
                                                         message: str) -> None:
    rig = _rig()
    with pytest.raises(MessageError, match=message):
        rig.check_command(rate, total)
    assert rig.plant.total_microsteps == 0 and rig.state.cart_velocity_m_s == 0.0


def test_the_reachable_total_grows_with_the_samples_since_the_last_command() -> None:
    rig = _rig()
    rig.check_command(80000.0, 81)          # v_max for one sample, plus rounding
    with pytest.raises(MessageError):
        rig.check_command(80000.0, 82)
    for _ in range(3):
        rig.coast()
    rig.check_command(80000.0, 4 * 80 + 1)  # four samples at v_max


def test_pushes_are_bounded_and_a_non_finite_state_is_a_fault() -> None:
    rig = _rig(**{'safety.max_push_rad_s': 5.0})
    rig.push(5.0)
    with pytest.raises(MessageError, match='beyond safety.max_push_rad_s = 5'):
        rig.push(1e308)
    with pytest.raises(MessageError):
        rig.push(math.nan)
    assert rig.state.pendulum_rate_rad_s == 5.0
    rig.plant._theta = (math.inf, 0.0)  # what no accepted input can do, forced here
    rig.coast()
    assert rig.fault is not None and 'not finite' in rig.fault
    state = rig.state
    rig.coast()  # a faulted rig takes nothing more
    assert rig.state[0] == state[0]


def test_end_stops_are_counted() -> None:
    scenario = dataclasses.replace(get_scenario('stabilization'),
                                   initial_state=PlantState(0.49995, 0.0, 0.0, 0.0))
    rig = SimulatedRig(Config(), scenario)
    rig.apply(8000.0, 8)
    assert rig.at_end_stop and rig.end_stop_hits == 1


def test_the_recorder_gate_holds_samples_beyond_the_lead_while_a_recorder_is_there() -> None:
    gate = RecorderGate(lead_ns=500)
    assert not gate.must_hold(10_000)  # no recorder: the run goes as fast as it goes
    gate.present = True
    assert gate.must_hold(0)  # a recorder that has not reported yet
    gate.report(-1)  # subscribed, nothing recorded
    assert not gate.must_hold(0) and not gate.must_hold(499) and gate.must_hold(500)
    gate.report(1000)
    assert not gate.must_hold(1500) and gate.must_hold(1501)
    gate.report(200)  # a late report never moves the progress back
    assert not gate.must_hold(1500)
    gate.present = False  # the recorder went: nothing to wait for
    assert not gate.must_hold(10**9)
