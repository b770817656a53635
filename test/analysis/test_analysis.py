"""Bag analysis: CDR decoding against rosbags, metrics against closed forms, outputs."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from cip_ros.analysis import (
    analyze_run,
    disturbance_windows,
    load_run,
    markdown_table,
    paper_row,
    plot_runs,
    RunData,
    to_csv,
    to_json,
)
from cip_ros.analysis.cdr import decode_rows, stack_messages
from cip_ros.bags.errors import BagError
from cip_ros.bags.writer import BagWriter, ros_typestore
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.paper import TABLE_II, TABLE_III
from cip_ros.graph.wire import parse_message
from cip_ros.testing.synthetic import (
    accel_stamped_cdr,
    joint_state_cdr,
    loop_topic_values,
    LoopSignals,
    serialize_topic,
    write_loop_bag,
)
from cip_ros.tools import analyze

JS = 'sensor_msgs/msg/JointState'
AS = 'geometry_msgs/msg/AccelStamped'

# Bytes of rclpy 9.1.2 (Kilted, Fast-CDR) serialize_message: JointState(name=[cart,
# pendulum], position=[1, 2], stamp 7 s 9 ns). Padding holds garbage and 8 bytes trail the
# content (rosbags 0.11.9's deserialize_cdr rejects it: "CDR message size mismatch").
RCLPY_JOINT_STATE = bytes.fromhex(
    '00010000070000000900000001000000007af507020000000500000063617274004ff407090000007065'
    '6e64756c756d004ff407020000007011f507000000000000f03f00000000000000400000000000000000'
    '2a7f00001011f507')
# AccelStamped(frame_id='ab', accel.linear.x=1.5) from the same rclpy.
RCLPY_ACCEL = bytes.fromhex(
    '0001000000000000000000000300000061620007000000000000f83f0000000000000000000000000000'
    '0000000000000000000000000000000000000000000000000000')

T_END_S = 6.0
N = 6001  # 0, 1 ms, ..., 6 s: whole seconds for the rate statistics
AMPLITUDE_M = 0.1
OMEGA_RAD_S = np.pi  # period 2 s
THETA_RAD = 0.02
U_M_S2 = -0.5


def _signals(estimate_offset_m: float = 0.0) -> LoopSignals:
    t = np.arange(N) * 1e-3
    d = np.where((t >= 3.0) & (t < 5.0), 0.08, 0.0)
    return LoopSignals.make(t, AMPLITUDE_M * np.sin(OMEGA_RAD_S * t), THETA_RAD, U_M_S2, d,
                            estimate_offset_m=estimate_offset_m)


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('runs')
    write_loop_bag(root / 'smc_realtime', _signals(0.01), fast=True, latency_ramp_ms=1.0,
                   latency_ms={'stepper/command': 2.0},
                   drop_samples=[100, 101, 102, 103, 104, 2500, 4000, 5000],
                   drop_messages={'state_estimate': [10, 20, 30, 40],
                                  'command': list(range(3100, 3110))},
                   metadata={'controller_type': 'smc', 'alpha': 0.7,
                             'scenario': 'stabilization', 'mode': 'realtime',
                             'sample_rate_hz': 1000.0})
    write_loop_bag(root / 'ilqr_lockstep', _signals(0.01), storage='sqlite3', fast=True,
                   wall_clock=False, topics=[t for t in
                                             ('encoder/counts', 'joint_states',
                                              'state_estimate', 'command', 'disturbance')],
                   metadata={'controller_type': 'ilqr', 'scenario': 'stabilization',
                             'mode': 'lockstep', 'label': 'ILQR lock-step'})
    return {'smc': root / 'smc_realtime', 'ilqr': root / 'ilqr_lockstep'}


@pytest.fixture(scope='module')
def runs(bags: dict[str, Path]) -> dict[str, RunData]:
    return {key: load_run(path) for key, path in bags.items()}


# -- CDR ------------------------------------------------------------------------------------

def _random_messages(rng: np.random.Generator, count: int) -> list[tuple[str, bytes]]:
    out = []
    for k in range(count):
        stamp = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9))
        frame = ''.join(rng.choice(list('abcdef'), int(rng.integers(0, 6))))
        if k % 3 == 0:
            out.append((AS, accel_stamped_cdr(stamp, rng.normal(size=3), rng.normal(size=3),
                                              frame)))
        else:
            names = [f'j{i}' * int(rng.integers(1, 4)) for i in range(int(rng.integers(0, 4)))]
            sizes = [len(names) if rng.random() < 0.7 else 0 for _ in range(3)]
            position, velocity, effort = (rng.normal(size=s) for s in sizes)
            out.append((JS, joint_state_cdr(stamp, names, position, velocity, effort,
                                            frame_id=frame)))
    return out


def _reference(msgtype: str, data: bytes) -> tuple[int, dict[str, list[float]]]:
    msg = ros_typestore().deserialize_cdr(data, msgtype)
    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec  # type: ignore
    if msgtype == AS:
        lin, ang = msg.accel.linear, msg.accel.angular  # type: ignore[attr-defined]
        return stamp, {'linear': [lin.x, lin.y, lin.z], 'angular': [ang.x, ang.y, ang.z]}
    return stamp, {f: list(getattr(msg, f)) for f in ('position', 'velocity', 'effort')
                   if len(getattr(msg, f))}


def test_parse_message_equals_rosbags_deserializer() -> None:
    for msgtype, data in _random_messages(np.random.default_rng(1), 300):
        stamp, values = _reference(msgtype, data)
        parsed = parse_message(data, msgtype)
        assert parsed.stamp_ns == stamp
        assert {k: list(v) for k, v in parsed.values.items()} == values


def test_vectorised_decoder_equals_rosbags_deserializer() -> None:
    rng = np.random.default_rng(2)
    # One topic of fixed layout (the fast path) with some odd messages mixed in.
    stamps = rng.integers(0, 2**40, size=500)
    messages = [joint_state_cdr(int(s), ['cart', 'pendulum'], rng.normal(size=2),
                                rng.normal(size=2)) for s in stamps]
    messages[17] = joint_state_cdr(5, ['carT', 'pendulum'], [1.0, 2.0], [3.0, 4.0])
    messages[42] = joint_state_cdr(6, ['cart', 'pendulum'], [1.0, 2.0], [3.0, 4.0],
                                   frame_id='x')
    decoded = 0
    for index, rows in stack_messages(messages):
        for rows_index, block in decode_rows(rows, JS):
            for j, i in enumerate(index[rows_index]):
                stamp, values = _reference(JS, messages[i])
                assert block.stamp_ns[j] == stamp
                assert {k: list(v[j]) for k, v in block.fields.items()} == values
                decoded += 1
    assert decoded == len(messages)
    accels = [accel_stamped_cdr(int(s), rng.normal(size=3)) for s in stamps[:100]]
    ((index, rows),) = stack_messages(accels)
    ((_, block),) = decode_rows(rows, AS)
    for j, i in enumerate(index):
        stamp, values = _reference(AS, accels[i])
        assert block.stamp_ns[j] == stamp and list(block.fields['linear'][j]) == values['linear']


def test_decoder_reads_rclpy_bytes_with_garbage_padding_and_trailing_bytes() -> None:
    parsed = parse_message(RCLPY_JOINT_STATE, JS)
    assert parsed.stamp_ns == 7_000_000_009
    assert parsed.names == ('cart', 'pendulum')
    assert parsed.values == {'position': (1.0, 2.0)}
    rows = np.frombuffer(RCLPY_JOINT_STATE * 3, dtype=np.uint8).reshape(3, -1).copy()
    rows[1, 17:20] = [1, 2, 3]  # other garbage in the frame_id padding: same layout
    ((index, block),) = decode_rows(rows, JS)
    assert list(index) == [0, 1, 2] and block.fields['position'].tolist() == [[1.0, 2.0]] * 3
    accel = parse_message(RCLPY_ACCEL, AS)
    assert accel.values['linear'] == (1.5, 0.0, 0.0) and accel.stamp_ns == 0


def test_decoder_rejects_malformed_messages() -> None:
    good = joint_state_cdr(1, ['cart'], [1.0])
    with pytest.raises(MessageError, match='not a CDR message'):
        parse_message(b'\x07\x07' + good[2:], JS)
    with pytest.raises(MessageError, match='ends inside a field'):
        parse_message(good[:-5], JS)
    with pytest.raises(MessageError, match='wrong message type'):
        parse_message(joint_state_cdr(1, ['cart', 'pendulum'], [1.0, 2.0], [3.0, 4.0]), AS)


def test_fast_synthetic_serialiser_equals_rosbags() -> None:
    t = np.arange(40) * 1e-3 + 1.23456789
    values = loop_topic_values(LoopSignals.make(t, np.sin(t), np.cos(t), t, 0.2))
    stamps = np.rint(t * 1e9).astype(np.int64)
    for name, topic in values.items():
        assert serialize_topic(topic, stamps, fast=True) == serialize_topic(topic, stamps), name


# -- loading --------------------------------------------------------------------------------

def test_fast_routes_equal_rosbags_anyreader(bags: dict[str, Path],
                                             runs: dict[str, RunData]) -> None:
    assert runs['smc'].reader == 'mcap' and runs['ilqr'].reader == 'sqlite3'
    for key, path in bags.items():
        generic = load_run(path, reader='anyreader')
        assert generic.reader == 'anyreader'
        fast = runs[key]
        assert set(generic.topics) == set(fast.topics)
        for name, series in generic.topics.items():
            other = fast.topics[name]
            assert series.names == other.names
            assert np.array_equal(series.log_time_ns, other.log_time_ns)
            assert series.stamp_ns is not None and other.stamp_ns is not None
            assert np.array_equal(series.stamp_ns, other.stamp_ns)
            assert series.fields.keys() == other.fields.keys()
            for field, values in series.fields.items():
                assert np.array_equal(values, other.fields[field]), (name, field)


def test_load_run_layout(runs: dict[str, RunData]) -> None:
    run = runs['smc']
    assert run.namespace == '/cip' and run.stamps_are_wall_time
    enc = run.series('encoder/counts')
    assert enc.count == N - 8 and enc.names == ('cart_encoder', 'pendulum_encoder')
    assert set(run.series('joint_states').fields) == {'position'}
    t = run.time_s('ground_truth/state')
    assert t[0] == 0.0 and t[-1] == pytest.approx(T_END_S)
    x = run.series('ground_truth/state').column('position', 'cart')
    assert np.allclose(x, AMPLITUDE_M * np.sin(OMEGA_RAD_S * t))
    assert np.allclose(run.series('command').column('linear', 'x'), U_M_S2)
    assert not runs['ilqr'].stamps_are_wall_time and runs['ilqr'].time_origin_ns == 0
    assert runs['ilqr'].name == 'ILQR lock-step'
    with pytest.raises(BagError, match='no topic /cip/stepper/command'):
        runs['ilqr'].series('stepper/command')
    with pytest.raises(BagError, match="no 'effort'"):
        enc.column('effort', 'cart_encoder')


# -- analysis -------------------------------------------------------------------------------

def test_metrics_have_closed_forms(runs: dict[str, RunData]) -> None:
    result = analyze_run(runs['ilqr'])  # no ground truth: the estimate is x + 0.01
    assert result.state_source == '/cip/state_estimate'
    half_periods = T_END_S * OMEGA_RAD_S / np.pi
    assert result.metrics.iae_theta == pytest.approx(THETA_RAD * T_END_S, rel=1e-9)
    assert result.metrics.iac == pytest.approx(abs(U_M_S2) * T_END_S, rel=1e-9)
    # |A sin(wt) + c| with c < A crosses zero away from the half-period marks: integrate
    # it in closed form, piecewise between the roots.
    c = 0.01
    exact = _abs_sine_integral(AMPLITUDE_M, OMEGA_RAD_S, c, 0.0, T_END_S)
    assert result.metrics.iae_x == pytest.approx(exact, rel=1e-5)

    truth = analyze_run(runs['smc'])
    assert truth.state_source == '/cip/ground_truth/state'
    assert truth.metrics.iae_x == pytest.approx(2 * AMPLITUDE_M / OMEGA_RAD_S * half_periods,
                                                rel=1e-5)
    assert truth.metrics.peak_cart_m == pytest.approx(AMPLITUDE_M, rel=1e-6)
    assert truth.metrics.peak_angle_rad == pytest.approx(THETA_RAD)
    windowed = analyze_run(runs['smc'], window=(2.0, 6.0))
    assert (windowed.metrics.start_s, windowed.metrics.end_s) == (2.0, 6.0)
    assert windowed.metrics.iae_x == pytest.approx(4 * 2 * AMPLITUDE_M / OMEGA_RAD_S, rel=1e-5)
    assert windowed.metrics.iac == pytest.approx(4 * abs(U_M_S2), rel=1e-6)
    assert windowed.metrics.steady_theta_min_rad == pytest.approx(THETA_RAD)
    assert windowed.metrics.settling_time_theta_s == np.inf
    with pytest.raises(ConfigError, match='after its start'):
        analyze_run(runs['smc'], window=(5.0, 5.0))
    with pytest.raises(ConfigError, match='holds 0 samples'):
        analyze_run(runs['smc'], window=(20.0, 30.0))


def _abs_sine_integral(a: float, w: float, c: float, lo: float, hi: float) -> float:
    def primitive(t: float) -> float:
        return float(-a / w * np.cos(w * t) + c * t)
    roots = []
    base = np.arcsin(-c / a)
    for k in range(-2, int(hi * w / np.pi) + 3):
        for r in (base + 2 * np.pi * k, np.pi - base + 2 * np.pi * k):
            if lo < r / w < hi:
                roots.append(r / w)
    edges = [lo, *sorted(roots), hi]
    pieces = [abs(primitive(b) - primitive(a_))
              for a_, b in zip(edges[:-1], edges[1:], strict=True)]
    return float(sum(pieces))


def test_dropped_samples_missing_messages_and_command_rate(runs: dict[str, RunData]) -> None:
    result = analyze_run(runs['smc'])
    assert result.sample_period_s == pytest.approx(1e-3)
    assert result.encoder_samples == N - 8
    assert result.dropped_samples == 8
    assert result.largest_gap_s == pytest.approx(6e-3)
    missing = {c.topic: c.missing for c in result.completeness}
    assert missing == {'/cip/joint_states': 0, '/cip/state_estimate': 4, '/cip/command': 10,
                       '/cip/stepper/command': 0, '/cip/stepper/applied_acceleration': 0,
                       '/cip/disturbance': 0, '/cip/ground_truth/state': 0}
    # Per second: [0, 1) lacks 5 samples, [2, 3), [4, 5) and [5, 6) one each, [3, 4) ten
    # commands, [1, 2) none. Sorted: 990 995 999 999 999 1000.
    assert result.command_rate_min_hz == 990.0
    assert result.command_rate_median_hz == 999.0
    assert result.command_rate_wall_hz == pytest.approx(1000.0, rel=0.01)
    lockstep = analyze_run(runs['ilqr'])
    assert lockstep.command_rate_wall_hz == pytest.approx(5000.0, rel=0.01)  # 5x sim speed
    assert lockstep.dropped_samples == 0
    assert {c.missing for c in lockstep.completeness} == {0}


def test_latency_in_real_time_and_not_in_sim_time(runs: dict[str, RunData]) -> None:
    result = analyze_run(runs['smc'])
    by_topic = {s.topic: s for s in result.latency}
    assert len(by_topic) == 8
    # Injected: 0.1 ms (encoder) ... plus a ramp of 0-0.99 ms; stepper/command 2 ms.
    enc = by_topic['/cip/encoder/counts']
    assert enc.median_ms == pytest.approx(0.1 + 0.495, abs=0.006)
    assert 0.1 + 0.97 <= enc.p99_ms <= 0.1 + 0.99 + 1e-6
    assert enc.max_ms == pytest.approx(0.1 + 0.99, abs=1e-6)
    assert result.end_to_end is not None
    assert result.end_to_end.median_ms == pytest.approx(2.0 + 0.495, abs=0.006)
    lockstep = analyze_run(runs['ilqr'])
    assert lockstep.latency == () and lockstep.end_to_end is None
    assert 'n/a (sim time)' in markdown_table([lockstep])


def test_paper_rows_follow_the_metadata() -> None:
    assert paper_row({'controller_type': 'ilqr', 'scenario': 'stabilization'}) == \
        {**TABLE_II['ilqr'], 'peak_cart_m': 0.26}
    assert paper_row({'controller': 'smc', 'alpha': 0.5, 'scenario': 'stabilization'}) == \
        TABLE_III[0.5]
    assert paper_row({'controller_type': 'smc', 'scenario': 'stabilization'}) == \
        {**TABLE_II['smc'], 'peak_cart_m': 0.18}
    assert paper_row({'controller_type': 'smc', 'alpha': 0.6,
                      'scenario': 'stabilization'}) is None
    assert paper_row({'controller_type': 'smc', 'scenario': 'disturbance'}) is None


def test_outputs_hold_both_runs(runs: dict[str, RunData], tmp_path: Path) -> None:
    analyses = [analyze_run(runs['smc']), analyze_run(runs['ilqr'])]
    table = markdown_table(analyses)
    header = table.splitlines()[0]
    assert 'smc_realtime' in header and 'ILQR lock-step' in header
    assert 'paper (Table III, alpha 0.7)' in header and 'paper (Table II, ILQR)' in header
    assert f'{TABLE_II["ilqr"]["iae_x"]:.4f}' in table and '16.0692' in table
    lines = table.splitlines()
    assert len({line.count(' | ') for line in lines[:1] + lines[2:]}) == 1
    assert lines[1].count('|') == lines[0].count(' | ') + 2
    assert 'paper' not in markdown_table(analyses, paper=False)
    data = json.loads(to_json(analyses))
    assert [d['name'] for d in data] == ['smc_realtime', 'ILQR lock-step']
    assert data[0]['metrics']['iac'] == pytest.approx(abs(U_M_S2) * T_END_S)
    assert data[0]['metrics']['settling_time_theta_s'] is None  # inf is not JSON
    text = to_csv(analyses, tmp_path / 'runs.csv')
    rows = list(csv.DictReader(io.StringIO((tmp_path / 'runs.csv').read_text())))
    assert text == (tmp_path / 'runs.csv').read_text()
    assert [r['name'] for r in rows] == ['smc_realtime', 'ILQR lock-step']
    assert float(rows[1]['iae_theta']) == pytest.approx(THETA_RAD * T_END_S)
    assert rows[1]['end_to_end_median_ms'] == ''


def test_figures_are_written(runs: dict[str, RunData], tmp_path: Path) -> None:
    ((start, end),) = disturbance_windows(runs['smc'])
    assert start == 3.0 and end == pytest.approx(4.999)
    paths = plot_runs([runs['smc'], runs['ilqr']], tmp_path / 'figs', dpi=60)
    assert {p.name for p in paths} == {'cart_position.png', 'pendulum_angle.png',
                                       'control_input.png', 'overview.png'}
    for path in paths:
        assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and path.stat().st_size > 5_000


# -- command line ---------------------------------------------------------------------------

def test_analyze_cli(bags: dict[str, Path], tmp_path: Path,
                     capsys: pytest.CaptureFixture[str]) -> None:
    argv = [str(bags['smc']), str(bags['ilqr'])]
    assert analyze.main(argv + ['--window', '0', '5', '--csv', str(tmp_path / 'a.csv'),
                                '--markdown', str(tmp_path / 'a.md')]) == 0
    out = capsys.readouterr().out
    assert out == (tmp_path / 'a.md').read_text() and 'ILQR lock-step' in out
    assert '0.000 - 5.000' in out and (tmp_path / 'a.csv').is_file()
    assert analyze.main(argv[:1] + ['--json']) == 0
    assert json.loads(capsys.readouterr().out)[0]['metrics']['iac'] == pytest.approx(3.0)
    assert analyze.main([str(tmp_path / 'missing')]) == 2
    assert 'does not exist' in capsys.readouterr().err
    broken = tmp_path / 'broken'
    with BagWriter(broken) as bag:
        bag.add_topic('/cip/command', AS)
    (broken / 'metadata.yaml').unlink()
    assert analyze.main([str(broken)]) == 2
    assert 'no metadata.yaml' in capsys.readouterr().err
    (tmp_path / 'garbage').mkdir()
    (tmp_path / 'garbage' / 'metadata.yaml').write_text('rosbag2_bagfile_information: [1')
    assert analyze.main([str(tmp_path / 'garbage')]) == 2
    assert 'analyze: error' in capsys.readouterr().err
    assert analyze.main(argv[:1] + ['--window', '5', '1']) == 2
