"""Runs side by side: a Markdown table, CSV rows and JSON (ROS-free)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
import csv
import io
import json
import math
from pathlib import Path
from typing import TextIO

from cip_ros.analysis.indices import LatencyStats, RunAnalysis
from cip_ros.bags.errors import BagError

Cell = Callable[[RunAnalysis], object]
"""A table cell of one run."""


def format_number(value: float | int | None, digits: int = 4, missing: str = 'n/a') -> str:
    """A number for a table: ``missing`` for None and NaN, ``not settled`` for +inf."""
    if value is None:
        return missing
    if isinstance(value, int):
        return str(value)
    if math.isnan(value):
        return missing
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


def _paper_label(item: RunAnalysis) -> str:
    if (item.controller or '').lower() == 'ilqr':
        return 'Table II, ILQR'
    alpha = 0.7 if item.alpha is None else item.alpha
    return f'Table III, alpha {alpha:g}'


def _escape(text: str) -> str:
    return text.replace('|', '\\|')


class _Columns:
    """The table's columns: each run, and its paper row after it where one applies."""

    def __init__(self, analyses: Sequence[RunAnalysis], paper: bool) -> None:
        self.columns: list[tuple[str, RunAnalysis, bool]] = []
        for item in analyses:
            self.columns.append((item.name, item, False))
            if paper and item.paper is not None:
                self.columns.append((f'paper ({_paper_label(item)})', item, True))

    def metric(self, key: str, digits: int = 4) -> list[str]:
        """A metric of every run, and the paper's value beside it."""
        cells = []
        for _, item, is_paper in self.columns:
            if is_paper:
                value = (item.paper or {}).get(key)
                cells.append(format_number(value, digits) if value is not None else '')
            else:
                cells.append(format_number(getattr(item.metrics, key), digits))
        return cells

    def run_only(self, cell: Cell) -> list[str]:
        """A figure of the runs only (blank in the paper columns)."""
        return ['' if is_paper else str(cell(item)) for _, item, is_paper in self.columns]


def _index_rows(cols: _Columns) -> list[tuple[str, list[str]]]:
    """Run description, the indices of eqs. (22)-(24) and the response figures."""
    def band(low: float, high: float) -> str:
        return f'[{format_number(low)}, {format_number(high)}]'

    return [
        ('controller', cols.run_only(lambda a: a.controller or 'n/a')),
        ('alpha', cols.run_only(lambda a: format_number(a.alpha, 3))),
        ('scenario', cols.run_only(lambda a: a.scenario or 'n/a')),
        ('mode', cols.run_only(lambda a: a.mode or 'n/a')),
        ('window (s)', cols.run_only(
            lambda a: f'{a.metrics.start_s:.3f} - {a.metrics.end_s:.3f}')),
        ('state from', cols.run_only(lambda a: a.state_source)),
        ('IAE_x (m s), eq. 22', cols.metric('iae_x')),
        ('IAE_theta (rad s), eq. 23', cols.metric('iae_theta')),
        ('IAC (m/s), eq. 24', cols.metric('iac')),
        ('peak abs(x - x_d) (m)', cols.metric('peak_cart_m')),
        ('peak abs(theta) (rad)', cols.metric('peak_angle_rad')),
        ('settling time x (s)', cols.metric('settling_time_x_s', 3)),
        ('settling time theta (s)', cols.metric('settling_time_theta_s', 3)),
        ('steady band x (m)', cols.run_only(
            lambda a: band(a.metrics.steady_x_min_m, a.metrics.steady_x_max_m))),
        ('steady band theta (rad)', cols.run_only(
            lambda a: band(a.metrics.steady_theta_min_rad, a.metrics.steady_theta_max_rad))),
    ]


def _missing_cell(topic: str) -> Cell:
    def cell(item: RunAnalysis) -> str:
        return next((str(c.missing) for c in item.completeness if c.topic == topic), 'n/a')
    return cell


def _latency_cell(topic: str) -> Cell:
    def cell(item: RunAnalysis) -> str:
        stats = next((s for s in item.latency if s.topic == topic), None)
        return _latency_text(stats, item.stamps_are_wall_time)
    return cell


def _health_rows(cols: _Columns, analyses: Sequence[RunAnalysis]) -> list[tuple[str, list[str]]]:
    """Command rates, encoder samples, completeness and latency."""
    rows: list[tuple[str, list[str]]] = [
        ('command rate median / min (1/s)', cols.run_only(
            lambda a: f'{format_number(a.command_rate_median_hz, 1)} / '
                      f'{format_number(a.command_rate_min_hz, 1)}')),
        ('command rate, wall clock (1/s)', cols.run_only(
            lambda a: format_number(a.command_rate_wall_hz, 1))),
        ('encoder samples', cols.run_only(lambda a: a.encoder_samples)),
        ('dropped encoder samples', cols.run_only(lambda a: a.dropped_samples)),
        ('largest encoder gap (ms)', cols.run_only(
            lambda a: format_number(a.largest_gap_s * 1e3, 3))),
    ]
    loop_topics = list(dict.fromkeys(c.topic for a in analyses for c in a.completeness))
    for topic in loop_topics:
        rows.append((f'missing on {topic}', cols.run_only(_missing_cell(topic))))
    latency_topics = list(dict.fromkeys(s.topic for a in analyses for s in a.latency))
    for topic in latency_topics or ['']:
        label = f'latency {topic} median / p99 (ms)' if topic else 'latency median / p99 (ms)'
        rows.append((label, cols.run_only(_latency_cell(topic))))
    rows.append(('end-to-end latency median / p99 (ms)', cols.run_only(
        lambda a: _latency_text(a.end_to_end, a.stamps_are_wall_time))))
    return rows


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
    cols = _Columns(analyses, paper)
    header = ['metric'] + [_escape(name) for name, _, _ in cols.columns]
    lines = ['| ' + ' | '.join(header) + ' |',
             '|' + '|'.join(['---'] + ['---:'] * len(cols.columns)) + '|']
    for label, cells in _index_rows(cols) + _health_rows(cols, analyses):
        lines.append('| ' + ' | '.join([label] + [_escape(c) for c in cells]) + ' |')
    return '\n'.join(lines) + '\n'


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

    Raises
    ------
    BagError
        If the file cannot be written.
    """
    rows = [a.flat() for a in analyses]
    keys = list(dict.fromkeys(k for row in rows for k in row))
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
