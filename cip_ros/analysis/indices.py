"""Per-run analysis of a recorded bag: the paper's indices and the loop's health.

``analyze_run`` computes, over a time window of the run, in one streaming pass over the
bag (memory independent of its length; :mod:`cip_ros.analysis.streaming`):

* IAE_x, IAE_theta and IAC (eqs. 22-24, trapezoid rule) from ``ground_truth/state`` when
  recorded (else ``state_estimate``) and the commanded acceleration u of ``command``
  (held between commands, as the stepper holds it);
* peak cart excursion, settling times and the steady-state band;
* how regularly commands came (messages per whole second of stamp time: median and
  minimum; and per second of log time);
* dropped encoder samples (gaps in ``encoder/counts`` stamps against the nominal period)
  and, per loop topic, encoder samples that never produced a message there;
* per-hop latency, each loop topic's log time - stamp (the age of the encoder sample
  when the recorder received the message), and end-to-end at ``stepper/command``;
  ``n/a`` unless the stamps are wall-clock time (see
  :mod:`cip_ros.analysis.metadata`).

Every median and p99 is the nearest-rank percentile of :mod:`cip_ros.core.stats`.

Run metadata the recorder sets (all optional): ``controller_type`` (``ilqr``/``smc``),
``alpha``, ``scenario``, ``mode``, ``time_base``, ``sensors``, ``sample_rate_hz``,
``x_ref_m``, ``label``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
import logging
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cip_ros.analysis.decoding import FIELDS, Part, STAMPS, TopicRequest
from cip_ros.analysis.model import RunData
from cip_ros.analysis.records import iter_decoded
from cip_ros.analysis.stamp_order import (
    DEFAULT_HOLDBACK_NS,
    Slice,
    StampMerger,
    StampOrderError,
)
from cip_ros.analysis.streaming import (
    CommandRates,
    EncoderAccounting,
    LatencyAccumulator,
    MetricsAccumulator,
    WindowClock,
)
from cip_ros.bags.errors import BagError
from cip_ros.bags.metadata import MetadataValue
from cip_ros.core.errors import ConfigError
from cip_ros.core.metrics import Metrics
from cip_ros.core.paper import paper_row as core_paper_row
from cip_ros.graph.topics import (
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

_LOG = logging.getLogger(__name__)

STATE_TOPICS = {t.name: t for t in (TRUE_STATE, STATE_ESTIMATE, JOINT_POSITIONS)}
"""Topics the indices can be computed from (``analyze_run(state=...)``)."""

DOWNSTREAM = (JOINT_POSITIONS, STATE_ESTIMATE, COMMAND, STEPPER_COMMAND,
              APPLIED_ACCELERATION, DISTURBANCE, TRUE_STATE)
"""Topics whose messages each derive from one encoder sample (completeness)."""

Column = tuple[str, str]
"""(field, name) of a value column, e.g. ``('position', 'cart')``."""


@dataclass(frozen=True)
class LatencyStats:
    """Log time - stamp of one topic over the window (ms; nearest-rank percentiles)."""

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
        Commands per second of log time, when log times are wall-clock time (NaN when
        the bag's ``time_base`` is ``sim``).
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

def metadata_text(metadata: Mapping[str, MetadataValue], *keys: str) -> str | None:
    """The first of ``keys`` set to a non-empty value, as text."""
    for key in keys:
        value = metadata.get(key)
        if value is not None and value != '':
            return str(value)
    return None


def metadata_number(metadata: Mapping[str, MetadataValue], key: str) -> float | None:
    """A finite number under ``key`` (numbers written as text too), else None."""
    value = metadata.get(key)
    if isinstance(value, bool) or value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def paper_row(metadata: Mapping[str, MetadataValue]) -> dict[str, float] | None:
    """The paper's figures a run is comparable with, from its metadata (core.paper)."""
    controller = (metadata_text(metadata, 'controller_type', 'controller') or '').lower()
    return core_paper_row(controller, metadata_number(metadata, 'alpha'),
                          metadata_text(metadata, 'scenario'))


# -- the pass over the bag -----------------------------------------------------------------

@dataclass(frozen=True)
class _Plan:
    """Which topics the analysis reads, and for what."""

    state: str
    command: str
    encoder: str | None
    downstream: tuple[str, ...]
    latency: tuple[str, ...]
    stamped: tuple[str, ...]

    @classmethod
    def of(cls, run: RunData, state_topic: Topic | None = None) -> _Plan:
        state = state_topic or (TRUE_STATE if run.has(TRUE_STATE) else STATE_ESTIMATE)
        for needed in (state, COMMAND):
            if not run.has(needed):
                wanted = run.topic_name(state_topic) if state_topic else \
                    f'{run.topic_name(STATE_ESTIMATE)} (or ground truth)'
                msg = (f'bag {run.path} has no messages on {run.topic_name(needed)}; the '
                       f'analysis needs {wanted} and {run.topic_name(COMMAND)}')
                raise BagError(msg)
        encoder = run.topic_name(ENCODER_COUNTS) if run.has(ENCODER_COUNTS) else None
        stamped = run.loop_topics()
        downstream = tuple(run.topic_name(t) for t in DOWNSTREAM
                           if encoder is not None and run.topic_name(t) in stamped)
        latency = tuple(run.topic_name(t) for t in LOOP_TOPICS
                        if run.stamps_are_wall_time and run.topic_name(t) in stamped)
        return cls(run.topic_name(state), run.topic_name(COMMAND), encoder, downstream,
                   latency, tuple(stamped))

    def columns(self) -> dict[str, tuple[Column, ...]]:
        """Value columns per topic read."""
        columns: dict[str, tuple[Column, ...]] = dict.fromkeys(self.stamped, ())
        columns[self.state] = (('position', CART_JOINT), ('position', PENDULUM_JOINT))
        columns[self.command] = (('linear', 'x'),)
        return columns


class ColumnReader:
    """Turns decoded parts into (stamps, logs, storage order, value columns) per topic.

    Remembers which fields and names ever occurred, so a column no message carries is
    reported as :meth:`cip_ros.analysis.records.TopicSeries.column` reports it.
    """

    def __init__(self, run: RunData, columns: Mapping[str, tuple[Column, ...]]) -> None:
        self.run = run
        self.columns = dict(columns)
        self.fields_seen: dict[str, set[str]] = {t: set() for t in columns}
        self.names_seen: dict[str, set[str]] = {t: set() for t in columns}

    def requests(self) -> dict[str, TopicRequest]:
        """What to ask the bag for."""
        return {t: TopicRequest(FIELDS, tuple(dict.fromkeys(f for f, _ in cols)))
                if cols else TopicRequest(STAMPS) for t, cols in self.columns.items()}

    def values(self, topic: str, part: Part) -> NDArray[np.float64]:
        """The topic's value columns of one part (NaN where a message lacks one)."""
        columns = self.columns[topic]
        out = np.full((part.log_ns.size, len(columns)), np.nan)
        block = part.block
        if block is None or not columns:
            return out
        self.fields_seen[topic].update(block.fields)
        self.names_seen[topic].update(block.names)
        for j, (field, name) in enumerate(columns):
            values = block.fields.get(field)
            if values is not None and name in block.names:
                k = block.names.index(name)
                if k < values.shape[1]:
                    out[:, j] = values[:, k]
        return out

    def check(self) -> None:
        """Raise the error a missing column gets.

        Raises
        ------
        BagError
            If a requested field or name occurred in no message of its topic.
        """
        for topic, columns in self.columns.items():
            msgtype = self.run.catalogue[topic].msgtype
            for field, name in columns:
                if field not in self.fields_seen[topic]:
                    have = ', '.join(sorted(self.fields_seen[topic])) or 'none'
                    msg = f'{topic} ({msgtype}) has no {field!r} values; it has {have}'
                    raise BagError(msg)
                if name not in self.names_seen[topic]:
                    msg = (f'{topic} has no column {name!r}; names are '
                           f'{sorted(self.names_seen[topic])}')
                    raise BagError(msg)


def stamp_ordered(run: RunData, reader: ColumnReader,
                  holdback_ns: int | None) -> Iterator[Slice]:
    """Slices of the reader's topics in stamp order (see :class:`StampMerger`).

    Raises
    ------
    StampOrderError
        If a stamp arrives below a frontier already released (``holdback_ns`` not None).
    BagError
        If the bag cannot be read.
    """
    merger = StampMerger({t: len(c) for t, c in reader.columns.items()}, holdback_ns)
    for decoded in iter_decoded(run, reader.requests()):
        for topic, parts in decoded.items():
            parts = [p for p in parts if p.stamp_ns is not None]
            if not parts:
                continue
            merger.add(topic, np.concatenate([_stamps(p) for p in parts]),
                       np.concatenate([p.log_ns for p in parts]),
                       np.concatenate([p.seq for p in parts]),
                       np.concatenate([reader.values(topic, p) for p in parts]))
        released = merger.release()
        if released is not None:
            yield released
    yield merger.finish()


def _stamps(part: Part) -> NDArray[np.int64]:
    assert part.stamp_ns is not None
    return part.stamp_ns


class _Pass:
    """The accumulators of one analysis, fed slice by slice."""

    def __init__(self, run: RunData, plan: _Plan, start_s: float | None, end_s: float | None,
                 *, x_band_m: float, theta_band_rad: float, steady_window_s: float) -> None:
        self.run = run
        self.plan = plan
        self.clock = WindowClock(start_s, end_s)
        self.metrics = MetricsAccumulator(
            self.clock, x_ref_m=metadata_number(run.metadata, 'x_ref_m') or 0.0,
            x_band_m=x_band_m, theta_band_rad=theta_band_rad, steady_window_s=steady_window_s)
        rate_hz = metadata_number(run.metadata, 'sample_rate_hz')
        self.encoder = EncoderAccounting(self.clock, 1.0 / rate_hz if rate_hz else None,
                                         list(plan.downstream))
        self.latency = {topic: LatencyAccumulator(self.clock) for topic in plan.latency}
        self.rates = CommandRates(self.clock)

    def take(self, piece: Slice) -> None:
        """One stamp-ordered slice."""
        samples = piece.samples
        if self.clock.origin_ns is None:
            firsts = [int(s.stamp_ns[0]) for s in samples.values() if s.count]
            if not firsts:
                return
            self.clock.origin_ns = min(firsts) if self.run.stamps_are_wall_time else 0
        state, command = samples[self.plan.state], samples[self.plan.command]
        self.metrics.add(state.stamp_ns, state.values, command.stamp_ns, command.values[:, 0],
                         piece.frontier_ns)
        encoder = samples[self.plan.encoder or self.plan.state]
        self.encoder.add(encoder.stamp_ns, {t: samples[t].stamp_ns for t in self.plan.downstream})
        for topic, latency in self.latency.items():
            latency.add(samples[topic].stamp_ns, samples[topic].log_ns)
        self.rates.add(command.stamp_ns, command.log_ns)

    def finish(self) -> None:
        """The window has closed: settle what waited for its end."""
        self.metrics.finish()
        self.encoder.finish()
        for latency in self.latency.values():
            latency.finish()

    def result(self) -> RunAnalysis:
        """The analysis (after :meth:`finish`).

        Raises
        ------
        ConfigError
            If the window holds fewer than two samples or a signal is not finite.
        """
        metrics = self.metrics.metrics()
        latency = []
        for topic, accumulator in self.latency.items():
            stats = accumulator.stats()
            if stats is not None:
                latency.append(LatencyStats(topic, *stats))
        end_to_end = next((s for s in latency
                           if s.topic == self.run.topic_name(STEPPER_COMMAND)), None)
        rate_median, rate_min = self.rates.rates()
        wall_rate = self.rates.wall_rate() if self.run.time_base.log_wall else math.nan
        metadata = self.run.metadata
        return RunAnalysis(
            name=self.run.name, path=str(self.run.path),
            controller=metadata_text(metadata, 'controller_type', 'controller'),
            alpha=metadata_number(metadata, 'alpha'), scenario=metadata_text(metadata, 'scenario'),
            mode=metadata_text(metadata, 'mode'), state_source=self.plan.state, metrics=metrics,
            sample_period_s=self.encoder.period(), encoder_samples=self.encoder.samples,
            dropped_samples=self.encoder.dropped(), largest_gap_s=self.encoder.largest_gap_s,
            completeness=tuple(TopicCompleteness(t, self.encoder.received[t],
                                                 self.encoder.missing[t])
                               for t in self.plan.downstream),
            command_rate_median_hz=rate_median, command_rate_min_hz=rate_min,
            command_rate_wall_hz=wall_rate,
            stamps_are_wall_time=self.run.stamps_are_wall_time, latency=tuple(latency),
            end_to_end=end_to_end, paper=paper_row(metadata), metadata=dict(metadata))


def analyze_run(run: RunData, window: tuple[float | None, float | None] | None = None, *,
                x_band_m: float = 0.005, theta_band_rad: float = 0.005,
                steady_window_s: float = 10.0, state: str | None = None) -> RunAnalysis:
    """Indices and loop health of one run over ``window`` (run time axis, s).

    One pass over the bag in stamp order with bounded memory; should a topic's stamps
    go back further than the merge's holdback (:mod:`cip_ros.analysis.stamp_order`), a
    second pass keeps the whole run in memory to get the same exact result.

    Parameters
    ----------
    run : RunData
        From :func:`cip_ros.analysis.loading.load_run`.
    window : (start, end), optional
        Time window (s); None or a None end means the start or end of the data.
    x_band_m, theta_band_rad : float
        Settling bands of the errors (m, rad).
    steady_window_s : float
        Length of the steady-state band's window at the end (s).
    state : str, optional
        The topic whose positions the indices are computed from: ``ground_truth/state``,
        ``state_estimate`` or ``joint_states`` (the encoder reading, as a rig computes
        them). Default: the ground truth when the bag has it, else the estimate.

    Raises
    ------
    BagError
        If the bag lacks the state or command topic, or cannot be read.
    ConfigError
        If the window holds fewer than two samples or the signals are not finite.
    """
    if state is not None and state not in STATE_TOPICS:
        msg = f'state = {state!r} is not one of {", ".join(STATE_TOPICS)}'
        raise ConfigError(msg)
    plan = _Plan.of(run, STATE_TOPICS[state] if state is not None else None)
    start, end = window if window is not None else (None, None)
    if start is not None and end is not None and not end > start:
        msg = f'window end {end} s must be after its start {start} s'
        raise ConfigError(msg)
    reader = ColumnReader(run, plan.columns())
    for holdback in (DEFAULT_HOLDBACK_NS, None):
        analysis = _Pass(run, plan, start, end, x_band_m=x_band_m,
                         theta_band_rad=theta_band_rad, steady_window_s=steady_window_s)
        try:
            for piece in stamp_ordered(run, reader, holdback):
                analysis.take(piece)
        except StampOrderError as err:
            _LOG.warning('%s: %s; reading it again in one piece', run.path, err)
            continue
        break
    analysis.finish()
    reader.check()
    if run.stamps_are_wall_time and analysis.clock.origin_ns is not None:
        run.set_time_origin(analysis.clock.origin_ns)
    return analysis.result()
