"""Per-run analysis of a recorded bag: the paper's indices, loop health and figures.

``analyze_run`` computes, over a time window of the run:

* IAE_x, IAE_theta and IAC (eqs. 22-24) with :func:`cip_ros.core.metrics.compute_metrics`,
  from ``ground_truth/state`` when recorded (else ``state_estimate``) and the commanded
  acceleration u of ``command`` (held between commands, as the stepper holds it);
* peak cart excursion, settling times and the steady-state band;
* how regularly commands came (messages per second of stamp time: median and minimum);
* dropped encoder samples (gaps in ``encoder/counts`` stamps against the nominal period)
  and, per loop topic, encoder samples that never produced a message there;
* per-hop latency, each loop topic's log time - stamp (the age of the encoder sample
  when the recorder received the message), and end-to-end at ``stepper/command``;
  ``n/a`` when the stamps are sim time.

Run metadata the recorder sets (all optional): ``controller_type`` (``ilqr``/``smc``),
``alpha``, ``scenario``, ``mode``, ``sensors``, ``sample_rate_hz``, ``x_ref_m``, ``label``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
import csv
from dataclasses import asdict, dataclass
import io
import json
import math
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from cip_ros.analysis.bagdata import RunData
from cip_ros.bags.errors import BagError
from cip_ros.bags.writer import MetadataValue
from cip_ros.core.errors import ConfigError
from cip_ros.core.metrics import compute_metrics, Metrics
from cip_ros.core.paper import PEAK_CART_M, TABLE_II, TABLE_III
from cip_ros.topics import (
    APPLIED_ACCELERATION,
    CART_JOINT,
    COMMAND,
    DISTURBANCE,
    ENCODER_COUNTS,
    JOINT_POSITIONS,
    LOOP_TOPICS,
    PENDULUM_JOINT,
    STATE_ESTIMATE,
    STEPPER_COMMAND,
    Topic,
    TRUE_STATE,
)

DEFAULT_SAMPLE_RATE_HZ = 1000.0
DISTURBANCE_THRESHOLD_M_S2 = 1e-9
"""|d_m| above which a sample counts as disturbed (m/s^2)."""

_DOWNSTREAM = (JOINT_POSITIONS, STATE_ESTIMATE, COMMAND, STEPPER_COMMAND,
               APPLIED_ACCELERATION, DISTURBANCE, TRUE_STATE)


@dataclass(frozen=True)
class LatencyStats:
    """Log time - stamp of one topic over the window (ms)."""

    topic: str
    samples: int
    median_ms: float
    p99_ms: float
    max_ms: float


@dataclass(frozen=True)
class TopicCompleteness:
    """Messages of one loop topic against the encoder samples of the window."""

    topic: str
    received: int
    missing: int
    """Encoder samples of the window with no message of this stamp on the topic."""


@dataclass(frozen=True)
class RunAnalysis:
    """Everything ``analyze_run`` finds about one run.

    Attributes
    ----------
    name, path : str
        Label and bag folder of the run.
    controller, scenario, mode : str or None
        From the run metadata.
    alpha : float or None
        Reaching-law power of the SMC (metadata).
    state_source : str
        Topic the cart position and pendulum angle came from.
    metrics : Metrics
        Indices and response figures over the window (``metrics.start_s/end_s``).
    sample_period_s : float
        Nominal encoder period (metadata ``sample_rate_hz``, else the median gap).
    encoder_samples, dropped_samples : int
        Encoder messages in the window, and samples missing from its stamp sequence.
    largest_gap_s : float
        Longest interval between consecutive encoder stamps.
    completeness : tuple of TopicCompleteness
        Per downstream loop topic present in the bag.
    command_rate_median_hz, command_rate_min_hz : float
        Commands per second of stamp time, over the whole seconds of the window.
    command_rate_wall_hz : float
        Commands per second of log (wall-clock) time.
    stamps_are_wall_time : bool
        Whether latencies are meaningful.
    latency : tuple of LatencyStats
        Per loop topic (empty in sim time).
    end_to_end : LatencyStats or None
        ``stepper/command`` (None in sim time).
    paper : dict or None
        The paper's Table II/III row (and peak cart excursion) for this run.
    """

    name: str
    path: str
    controller: str | None
    alpha: float | None
    scenario: str | None
    mode: str | None
    state_source: str
    metrics: Metrics
    sample_period_s: float
    encoder_samples: int
    dropped_samples: int
    largest_gap_s: float
    completeness: tuple[TopicCompleteness, ...]
    command_rate_median_hz: float
    command_rate_min_hz: float
    command_rate_wall_hz: float
    stamps_are_wall_time: bool
    latency: tuple[LatencyStats, ...]
    end_to_end: LatencyStats | None
    paper: dict[str, float] | None
    metadata: Mapping[str, MetadataValue]

    def as_dict(self) -> dict[str, Any]:
        """Nested mapping for JSON (``inf``/NaN become None)."""
        result = asdict(self)
        result['metadata'] = dict(self.metadata)
        cleaned: dict[str, Any] = _finite(result)
        return cleaned

    def flat(self) -> dict[str, Any]:
        """One-level mapping for CSV (latency and completeness spread into columns)."""
        row: dict[str, Any] = {
            'name': self.name, 'path': self.path, 'controller': self.controller,
            'alpha': self.alpha, 'scenario': self.scenario, 'mode': self.mode,
            'state_source': self.state_source, **self.metrics.as_dict(),
            'sample_period_s': self.sample_period_s, 'encoder_samples': self.encoder_samples,
            'dropped_samples': self.dropped_samples, 'largest_gap_s': self.largest_gap_s,
            'command_rate_median_hz': self.command_rate_median_hz,
            'command_rate_min_hz': self.command_rate_min_hz,
            'command_rate_wall_hz': self.command_rate_wall_hz,
            'stamps_are_wall_time': self.stamps_are_wall_time,
        }
        for item in self.completeness:
            row[f'missing[{item.topic}]'] = item.missing
        for stats in self.latency:
            row[f'latency_median_ms[{stats.topic}]'] = stats.median_ms
            row[f'latency_p99_ms[{stats.topic}]'] = stats.p99_ms
        if self.end_to_end is not None:
            row['end_to_end_median_ms'] = self.end_to_end.median_ms
            row['end_to_end_p99_ms'] = self.end_to_end.p99_ms
        for key, value in (self.paper or {}).items():
            row[f'paper_{key}'] = value
        return row


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


# -- metadata helpers ----------------------------------------------------------------------

def _text(metadata: Mapping[str, MetadataValue], *keys: str) -> str | None:
    for key in keys:
        value = metadata.get(key)
        if value is not None and value != '':
            return str(value)
    return None


def _number(metadata: Mapping[str, MetadataValue], key: str) -> float | None:
    value = metadata.get(key)
    if isinstance(value, bool) or value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def paper_row(metadata: Mapping[str, MetadataValue]) -> dict[str, float] | None:
    """The paper's figures a run is comparable with, from its metadata.

    Tables II/III are the stabilisation experiment: ILQR is Table II's row, SMC is
    Table III's row of the run's alpha (0.7, Table II's SMC, when alpha is not set).
    Runs of another scenario (or without one) have no paper row.
    """
    scenario = _text(metadata, 'scenario')
    controller = (_text(metadata, 'controller_type', 'controller') or '').lower()
    if scenario != 'stabilization':
        return None
    if controller == 'ilqr':
        return {**TABLE_II['ilqr'], 'peak_cart_m': PEAK_CART_M['ilqr']}
    if controller == 'smc':
        alpha = _number(metadata, 'alpha')
        alpha = 0.7 if alpha is None else round(alpha, 3)
        row = TABLE_III.get(alpha)
        if row is None:
            return None
        extra = {'peak_cart_m': PEAK_CART_M['smc']} if alpha == 0.7 else {}
        return {**row, **extra}
    return None


# -- analysis ------------------------------------------------------------------------------

def _by_stamp(run: RunData, topic: Topic) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    t = run.time_s(topic)
    order = np.argsort(t, kind='stable')
    return t[order], order


def _in_window(t: NDArray[np.floating[Any]], lo: float, hi: float) -> NDArray[np.bool_]:
    return (t >= lo - 1e-9) & (t <= hi + 1e-9)


def _latency(run: RunData, topic: Topic, lo: float, hi: float) -> LatencyStats | None:
    if not run.has(topic):
        return None
    series = run.series(topic)
    if series.stamp_ns is None:
        return None
    mask = _in_window(run.time_s(topic), lo, hi)
    if not mask.any():
        return None
    age_ms = (series.log_time_ns[mask] - series.stamp_ns[mask]) * 1e-6
    return LatencyStats(run.topic_name(topic), int(age_ms.size), float(np.median(age_ms)),
                        float(np.percentile(age_ms, 99)), float(age_ms.max()))


def _command_rates(t_cmd: NDArray[np.float64], lo: float, hi: float) -> tuple[float, float]:
    span = hi - lo
    if span <= 0.0:
        return math.nan, math.nan
    whole = int(math.floor(span + 1e-9))
    if whole < 1:
        rate = int(((t_cmd >= lo) & (t_cmd <= hi)).sum()) / span
        return rate, rate
    inside = t_cmd[(t_cmd >= lo) & (t_cmd < lo + whole)]
    counts = np.bincount(np.floor(inside - lo).astype(np.intp), minlength=whole)[:whole]
    return float(np.median(counts)), float(counts.min())


def analyze_run(run: RunData, window: tuple[float | None, float | None] | None = None, *,
                x_band_m: float = 0.005, theta_band_rad: float = 0.005,
                steady_window_s: float = 10.0) -> RunAnalysis:
    """Indices and loop health of one run over ``window`` (run time axis, s).

    Parameters
    ----------
    run : RunData
        From :func:`cip_ros.analysis.bagdata.load_run`.
    window : (start, end), optional
        Time window (s); None or a None end means the start or end of the data.
    x_band_m, theta_band_rad : float
        Settling bands of the errors (m, rad).
    steady_window_s : float
        Length of the steady-state band's window at the end (s).

    Raises
    ------
    BagError
        If the bag lacks the state or command topic.
    ConfigError
        If the window holds fewer than two samples or the signals are not finite.
    """
    state_topic = TRUE_STATE if run.has(TRUE_STATE) else STATE_ESTIMATE
    for needed in (state_topic, COMMAND):
        if not run.has(needed):
            msg = (f'bag {run.path} has no messages on {run.topic_name(needed)}; the analysis '
                   f'needs {run.topic_name(STATE_ESTIMATE)} (or ground truth) and '
                   f'{run.topic_name(COMMAND)}')
            raise BagError(msg)
    state = run.series(state_topic)
    t, order = _by_stamp(run, state_topic)
    x = state.column('position', CART_JOINT)[order]
    theta = state.column('position', PENDULUM_JOINT)[order]
    t_cmd, cmd_order = _by_stamp(run, COMMAND)
    u_cmd = run.series(COMMAND).column('linear', 'x')[cmd_order]
    held = np.searchsorted(t_cmd, t + 1e-9, side='right') - 1
    u = np.where(held >= 0, u_cmd[np.clip(held, 0, None)], 0.0)  # u = 0 before the first

    start, end = window if window is not None else (None, None)
    if start is not None and end is not None and not end > start:
        msg = f'window end {end} s must be after its start {start} s'
        raise ConfigError(msg)
    metadata = run.metadata
    x_ref = _number(metadata, 'x_ref_m') or 0.0
    metrics = compute_metrics(t, x, theta, u, start_s=start, end_s=end, x_ref_m=x_ref,
                              x_band_m=x_band_m, theta_band_rad=theta_band_rad,
                              steady_window_s=steady_window_s)
    lo, hi = metrics.start_s, metrics.end_s

    rate_hz = _number(metadata, 'sample_rate_hz')
    encoder = run.series(ENCODER_COUNTS) if run.has(ENCODER_COUNTS) else state
    enc_stamps = np.unique(encoder.stamp_ns if encoder.stamp_ns is not None
                           else np.zeros(0, np.int64))
    enc_stamps = enc_stamps[_in_window((enc_stamps - run.time_origin_ns) * 1e-9, lo, hi)]
    t_enc = (enc_stamps - run.time_origin_ns) * 1e-9
    gaps = np.diff(t_enc)
    period = 1.0 / rate_hz if rate_hz else (float(np.median(gaps)) if gaps.size else math.nan)
    if gaps.size and period > 0.0:
        dropped = int(np.clip(np.rint(gaps / period) - 1, 0, None).sum())
        largest = float(gaps.max())
    else:
        dropped, largest = 0, 0.0
    completeness = []
    for topic in _DOWNSTREAM if run.has(ENCODER_COUNTS) else ():
        if not run.has(topic):
            continue
        stamps = run.series(topic).stamp_ns
        if stamps is None:
            continue
        present = np.isin(enc_stamps, stamps)
        received = int(_in_window((stamps - run.time_origin_ns) * 1e-9, lo, hi).sum())
        completeness.append(TopicCompleteness(run.topic_name(topic), received,
                                              int((~present).sum())))

    rate_median, rate_min = _command_rates(t_cmd, lo, hi)
    cmd_log = run.series(COMMAND).log_time_ns
    wall_span_s = (int(cmd_log.max()) - int(cmd_log.min())) * 1e-9 if cmd_log.size > 1 else 0.0
    wall_rate = (cmd_log.size - 1) / wall_span_s if wall_span_s > 0 else math.nan

    latency: list[LatencyStats] = []
    end_to_end = None
    if run.stamps_are_wall_time:
        for topic in LOOP_TOPICS:
            stats = _latency(run, topic, lo, hi)
            if stats is not None:
                latency.append(stats)
                if topic.name == STEPPER_COMMAND.name:
                    end_to_end = stats

    return RunAnalysis(
        name=run.name, path=str(run.path),
        controller=_text(metadata, 'controller_type', 'controller'),
        alpha=_number(metadata, 'alpha'), scenario=_text(metadata, 'scenario'),
        mode=_text(metadata, 'mode'), state_source=run.topic_name(state_topic),
        metrics=metrics, sample_period_s=period, encoder_samples=int(t_enc.size),
        dropped_samples=dropped, largest_gap_s=largest, completeness=tuple(completeness),
        command_rate_median_hz=rate_median, command_rate_min_hz=rate_min,
        command_rate_wall_hz=wall_rate, stamps_are_wall_time=run.stamps_are_wall_time,
        latency=tuple(latency), end_to_end=end_to_end, paper=paper_row(metadata),
        metadata=dict(metadata))


# -- outputs -------------------------------------------------------------------------------

def _fmt(value: float | int | None, digits: int = 4) -> str:
    if value is None:
        return 'n/a'
    if isinstance(value, int):
        return str(value)
    if math.isnan(value):
        return 'n/a'
    if math.isinf(value):
        return 'not settled' if value > 0 else '-inf'
    return f'{value:.{digits}g}' if abs(value) >= 1e4 or (value and abs(value) < 1e-3) \
        else f'{value:.{digits}f}'


def _latency_text(stats: LatencyStats | None, wall: bool) -> str:
    if not wall:
        return 'n/a (sim time)'
    if stats is None:
        return 'n/a'
    return f'{stats.median_ms:.3f} / {stats.p99_ms:.3f}'


def markdown_table(analyses: Sequence[RunAnalysis], *, paper: bool = True) -> str:
    """Runs side by side, one column each, with the paper's row beside a run it applies to.

    Parameters
    ----------
    analyses : sequence of RunAnalysis
    paper : bool
        Add a "paper" column after each run whose metadata names a Table II/III row.
    """
    if not analyses:
        return '(no runs)\n'
    columns: list[tuple[str, RunAnalysis, bool]] = []
    for item in analyses:
        columns.append((item.name, item, False))
        if paper and item.paper is not None:
            columns.append((f'paper ({_paper_label(item)})', item, True))
    loop_topics: list[str] = []
    for item in analyses:
        for part in item.completeness:
            if part.topic not in loop_topics:
                loop_topics.append(part.topic)
    latency_topics: list[str] = []
    for item in analyses:
        for stats in item.latency:
            if stats.topic not in latency_topics:
                latency_topics.append(stats.topic)

    def metric(key: str, digits: int = 4) -> list[str]:
        cells = []
        for _, item, is_paper in columns:
            if is_paper:
                value = (item.paper or {}).get(key)
                cells.append(_fmt(value, digits) if value is not None else '')
            else:
                cells.append(_fmt(getattr(item.metrics, key), digits))
        return cells

    def run_only(func: Any) -> list[str]:
        return ['' if is_paper else str(func(item)) for _, item, is_paper in columns]

    rows: list[tuple[str, list[str]]] = [
        ('controller', run_only(lambda a: a.controller or 'n/a')),
        ('alpha', run_only(lambda a: _fmt(a.alpha, 3))),
        ('scenario', run_only(lambda a: a.scenario or 'n/a')),
        ('mode', run_only(lambda a: a.mode or 'n/a')),
        ('window (s)', run_only(lambda a: f'{a.metrics.start_s:.3f} - {a.metrics.end_s:.3f}')),
        ('state from', run_only(lambda a: a.state_source)),
        ('IAE_x (m s), eq. 22', metric('iae_x')),
        ('IAE_theta (rad s), eq. 23', metric('iae_theta')),
        ('IAC (m/s), eq. 24', metric('iac')),
        ('peak abs(x - x_d) (m)', metric('peak_cart_m')),
        ('peak abs(theta) (rad)', metric('peak_angle_rad')),
        ('settling time x (s)', metric('settling_time_x_s', 3)),
        ('settling time theta (s)', metric('settling_time_theta_s', 3)),
        ('steady band x (m)', run_only(
            lambda a: f'[{_fmt(a.metrics.steady_x_min_m)}, {_fmt(a.metrics.steady_x_max_m)}]')),
        ('steady band theta (rad)', run_only(
            lambda a: f'[{_fmt(a.metrics.steady_theta_min_rad)}, '
                      f'{_fmt(a.metrics.steady_theta_max_rad)}]')),
        ('command rate median / min (1/s)', run_only(
            lambda a: f'{_fmt(a.command_rate_median_hz, 1)} / {_fmt(a.command_rate_min_hz, 1)}')),
        ('command rate, wall clock (1/s)', run_only(lambda a: _fmt(a.command_rate_wall_hz, 1))),
        ('encoder samples', run_only(lambda a: a.encoder_samples)),
        ('dropped encoder samples', run_only(lambda a: a.dropped_samples)),
        ('largest encoder gap (ms)', run_only(lambda a: _fmt(a.largest_gap_s * 1e3, 3))),
    ]
    for topic in loop_topics:
        rows.append((f'missing on {topic}', run_only(
            lambda a, topic=topic: next((str(c.missing) for c in a.completeness
                                         if c.topic == topic), 'n/a'))))
    for topic in latency_topics or [t for t in ('latency',)]:
        label = f'latency {topic} median / p99 (ms)' if latency_topics else \
            'latency median / p99 (ms)'
        rows.append((label, run_only(
            lambda a, topic=topic: _latency_text(
                next((s for s in a.latency if s.topic == topic), None),
                a.stamps_are_wall_time))))
    rows.append(('end-to-end latency median / p99 (ms)', run_only(
        lambda a: _latency_text(a.end_to_end, a.stamps_are_wall_time))))

    header = ['metric'] + [_escape(name) for name, _, _ in columns]
    lines = ['| ' + ' | '.join(header) + ' |',
             '|' + '|'.join(['---'] + ['---:'] * len(columns)) + '|']
    for label, cells in rows:
        lines.append('| ' + ' | '.join([label] + [_escape(c) for c in cells]) + ' |')
    return '\n'.join(lines) + '\n'


def _paper_label(item: RunAnalysis) -> str:
    if (item.controller or '').lower() == 'ilqr':
        return 'Table II, ILQR'
    alpha = 0.7 if item.alpha is None else item.alpha
    return f'Table III, alpha {alpha:g}'


def _escape(text: str) -> str:
    return text.replace('|', '\\|')


def to_json(analyses: Sequence[RunAnalysis]) -> str:
    """All analyses as a JSON list (non-finite numbers as null)."""
    return json.dumps([a.as_dict() for a in analyses], indent=2, sort_keys=False)


def to_csv(analyses: Sequence[RunAnalysis], target: str | Path | TextIO | None = None) -> str:
    """One row per run (columns: the union of :meth:`RunAnalysis.flat` keys).

    Parameters
    ----------
    target : path or text file, optional
        Where to write it as well.

    Returns
    -------
    str
        The CSV text.
    """
    rows = [a.flat() for a in analyses]
    keys: list[str] = []
    for row in rows:
        keys.extend(k for k in row if k not in keys)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator='\n')
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ('' if row.get(k) is None else row.get(k)) for k in keys})
    text = buffer.getvalue()
    if isinstance(target, (str, Path)):
        try:
            Path(target).write_text(text, encoding='utf-8')
        except OSError as err:
            msg = f'cannot write CSV {target}: {err}'
            raise BagError(msg) from err
    elif target is not None:
        target.write(text)
    return text


# -- figures -------------------------------------------------------------------------------

def disturbance_windows(run: RunData, *, merge_gap_s: float = 0.05) -> list[tuple[float, float]]:
    """(start, end) of the stretches where ``disturbance`` is nonzero (run time, s)."""
    if not run.has(DISTURBANCE):
        return []
    t, order = _by_stamp(run, DISTURBANCE)
    d = run.series(DISTURBANCE).column('linear', 'x')[order]
    active = np.abs(np.nan_to_num(d)) > DISTURBANCE_THRESHOLD_M_S2
    if not active.any():
        return []
    edges = np.diff(np.concatenate([[0], active.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    windows: list[tuple[float, float]] = []
    for a, b in zip(starts, ends, strict=True):
        lo, hi = float(t[a]), float(t[b])
        if windows and lo - windows[-1][1] <= merge_gap_s:
            windows[-1] = (windows[-1][0], hi)
        else:
            windows.append((lo, hi))
    return windows


def _signals(run: RunData) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    state_topic = TRUE_STATE if run.has(TRUE_STATE) else STATE_ESTIMATE
    out = {}
    if run.has(state_topic):
        t, order = _by_stamp(run, state_topic)
        state = run.series(state_topic)
        out['x'] = (t, state.column('position', CART_JOINT)[order])
        out['theta'] = (t, state.column('position', PENDULUM_JOINT)[order])
    if run.has(COMMAND):
        t, order = _by_stamp(run, COMMAND)
        out['u'] = (t, run.series(COMMAND).column('linear', 'x')[order])
    return out


def _decimate(t: NDArray[np.float64], y: NDArray[np.float64],
              limit: int = 20000) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Keep plots light: min/max per bucket so peaks survive."""
    if t.size <= limit:
        return t, y
    buckets = limit // 2
    edges = np.linspace(0, t.size, buckets + 1).astype(np.intp)
    keep = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b > a:
            seg = y[a:b]
            keep.extend(sorted({a + int(np.nanargmin(seg)), a + int(np.nanargmax(seg))}))
    index = np.asarray(keep, dtype=np.intp)
    return t[index], y[index]


FIGURES = (
    ('cart_position', 'x', 'cart position x (m)', 'Cart position'),
    ('pendulum_angle', 'theta', 'pendulum angle θ (rad)', 'Pendulum angle'),
    ('control_input', 'u', 'control input u (m/s²)', 'Control input (commanded acceleration)'),
)
"""(file stem, signal, axis label, title) of the figures, after the paper's Figs. 3-8."""


def plot_runs(runs: Sequence[RunData], out_dir: str | Path, *,
              window: tuple[float | None, float | None] | None = None,
              dpi: int = 120) -> list[Path]:
    """Cart position, pendulum angle and control input over time, runs overlaid.

    Writes ``cart_position.png``, ``pendulum_angle.png``, ``control_input.png`` and
    ``overview.png`` (the three stacked) into ``out_dir``. Disturbance windows (nonzero
    ``disturbance``) are shaded.

    Returns
    -------
    list of Path
        The files written.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        msg = f'cannot create figure folder {out}: {err}'
        raise BagError(msg) from err
    signals = [_signals(run) for run in runs]
    shades = _merge_windows(w for run in runs for w in disturbance_windows(run))
    lo, hi = window if window is not None else (None, None)
    written: list[Path] = []

    def draw(ax: Any, key: str, label: str) -> None:
        for run, sig in zip(runs, signals, strict=True):
            if key not in sig:
                continue
            t, y = sig[key]
            mask = np.ones(t.size, dtype=bool)
            if lo is not None:
                mask &= t >= lo
            if hi is not None:
                mask &= t <= hi
            td, yd = _decimate(t[mask], y[mask])
            ax.plot(td, yd, linewidth=1.0, label=_legend(run))
        for i, (a, b) in enumerate(shades):
            ax.axvspan(a, b, color='tab:orange', alpha=0.15,
                       label='disturbance $d_m \\neq 0$' if i == 0 else None)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc='best', fontsize='small')

    for stem, key, label, title in FIGURES:
        fig, ax = plt.subplots(figsize=(8.0, 3.6), layout='constrained')
        draw(ax, key, label)
        ax.set_xlabel('time t (s)')
        ax.set_title(title)
        path = out / f'{stem}.png'
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        written.append(path)
    fig, axes = plt.subplots(3, 1, figsize=(8.0, 9.0), sharex=True, layout='constrained')
    for ax, (_, key, label, title) in zip(axes, FIGURES, strict=True):
        draw(ax, key, label)
        ax.set_title(title, fontsize='medium')
    axes[-1].set_xlabel('time t (s)')
    path = out / 'overview.png'
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    written.append(path)
    return written


def _legend(run: RunData) -> str:
    meta = run.metadata
    controller = _text(meta, 'controller_type', 'controller')
    parts = [run.name]
    details = []
    if controller:
        details.append(controller.upper())
        alpha = _number(meta, 'alpha')
        if controller.lower() == 'smc' and alpha is not None:
            details.append(f'α={alpha:g}')
    mode = _text(meta, 'mode')
    if mode:
        details.append(mode)
    if details:
        parts.append('(' + ', '.join(details) + ')')
    return ' '.join(parts)


def _merge_windows(windows: Iterable[tuple[float, float]]) -> list[tuple[float, float]]:
    merged: list[tuple[float, float]] = []
    for a, b in sorted(windows):
        if merged and a <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(b, merged[-1][1]))
        else:
            merged.append((a, b))
    return merged
