"""The paper's Figs. 3-8 from bags: cart position, pendulum angle, control input (ROS-free).

Each run is read once, in stamp order and in bounded memory. Long runs are decimated
for plotting by :class:`MinMaxDecimator`: per time bin, the smallest and the largest
sample (at their own times), with at least one bin per pixel column of the figure, so
every peak a full-resolution plot would show is drawn. Runs of up to two samples per
pixel column are drawn as they are.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cip_ros.analysis.indices import (
    ColumnReader,
    metadata_number,
    metadata_text,
    stamp_ordered,
)
from cip_ros.analysis.model import RunData
from cip_ros.analysis.stamp_order import DEFAULT_HOLDBACK_NS, Slice, StampOrderError
from cip_ros.analysis.streaming import GrowableArray
from cip_ros.bags.errors import BagError
from cip_ros.graph.topics import (
    CART_JOINT,
    COMMAND,
    DISTURBANCE,
    PENDULUM_JOINT,
    STATE_ESTIMATE,
    TRUE_STATE,
)

DISTURBANCE_THRESHOLD_M_S2 = 1e-9
"""|d_m| above which a sample counts as disturbed (m/s^2)."""

FIGURE_SIZE_IN = (8.0, 3.6)
OVERVIEW_SIZE_IN = (8.0, 9.0)

FIGURES = (
    ('cart_position', 'x', 'cart position x (m)', 'Cart position'),
    ('pendulum_angle', 'theta', 'pendulum angle θ (rad)', 'Pendulum angle'),
    ('control_input', 'u', 'control input u (m/s²)', 'Control input (commanded acceleration)'),
)
"""(file stem, signal, axis label, title) of the figures, after the paper's Figs. 3-8."""


class MinMaxDecimator:
    """Samples in time order, reduced to the min and max of each time bin.

    Up to ``2 * columns`` samples are kept as they are; beyond, the span is cut into
    bins of equal width, which double (neighbours merged) whenever there would be more
    than ``2 * columns`` of them: between ``columns`` and ``2 * columns`` bins, whatever
    the length. NaN samples are left out.
    """

    def __init__(self, columns: int) -> None:
        self.columns = max(1, int(columns))
        self._raw_t = GrowableArray(np.float64)
        self._raw_y = GrowableArray(np.float64)
        self._t0 = 0.0
        self._width = 0.0
        self._bins: NDArray[np.float64] | None = None  # (nbins, 4): t_min, y_min, t_max, y_max

    def add(self, t: NDArray[np.float64], y: NDArray[np.float64]) -> None:
        """Samples after every earlier one."""
        keep = ~np.isnan(y)
        t, y = t[keep], y[keep]
        if not t.size:
            return
        if self._bins is None:
            self._raw_t.extend(t)
            self._raw_y.extend(y)
            if self._raw_t.size > 2 * self.columns:
                self._start_bins()
            return
        self._add_binned(t, y)

    def _start_bins(self) -> None:
        t, y = self._raw_t.view(), self._raw_y.view()
        self._t0 = float(t[0])
        self._width = max(float(t[-1] - t[0]) / self.columns, 1e-12)
        self._bins = np.full((0, 4), np.nan)
        self._add_binned(t.copy(), y.copy())
        self._raw_t, self._raw_y = GrowableArray(np.float64), GrowableArray(np.float64)

    def _add_binned(self, t: NDArray[np.float64], y: NDArray[np.float64]) -> None:
        assert self._bins is not None
        index = np.floor((t - self._t0) / self._width).astype(np.intp)
        while int(index[-1]) >= 2 * self.columns:
            self._merge_pairs()
            index //= 2
        if index[-1] >= self._bins.shape[0]:
            grown = np.full((int(index[-1]) + 1, 4), np.nan)
            grown[:self._bins.shape[0]] = self._bins
            self._bins = grown
        for sign, col in ((1.0, 0), (-1.0, 2)):
            order = np.lexsort((sign * y, index))
            first = np.unique(index[order], return_index=True)[1]
            bins, pick = index[order][first], order[first]
            current = self._bins[bins, col + 1]
            better = np.isnan(current) | (sign * y[pick] < sign * current)
            self._bins[bins[better], col] = t[pick][better]
            self._bins[bins[better], col + 1] = y[pick][better]

    def _merge_pairs(self) -> None:
        assert self._bins is not None
        bins = self._bins
        if bins.shape[0] % 2:
            bins = np.vstack([bins, np.full((1, 4), np.nan)])
        left, right = bins[0::2], bins[1::2]
        merged = left.copy()
        take_min = np.isnan(left[:, 1]) | (right[:, 1] < left[:, 1])
        take_max = np.isnan(left[:, 3]) | (right[:, 3] > left[:, 3])
        merged[take_min, :2] = right[take_min, :2]
        merged[take_max, 2:] = right[take_max, 2:]
        self._bins = merged
        self._width *= 2.0

    def points(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The samples to draw, in time order."""
        if self._bins is None:
            return self._raw_t.view().copy(), self._raw_y.view().copy()
        bins = self._bins[~np.isnan(self._bins[:, 1])]
        first = np.where(bins[:, 0] <= bins[:, 2], 0, 2)
        second = 2 - first
        rows = np.arange(bins.shape[0])
        t = np.column_stack([bins[rows, first], bins[rows, second]])
        y = np.column_stack([bins[rows, first + 1], bins[rows, second + 1]])
        same = t[:, 0] == t[:, 1]
        keep = np.column_stack([np.ones(bins.shape[0], dtype=bool), ~same]).ravel()
        return t.ravel()[keep], y.ravel()[keep]


class DisturbanceWindows:
    """(start, end) of the stretches where |d| > threshold, stretches closer than a gap merged."""

    def __init__(self, merge_gap_s: float = 0.05) -> None:
        self.merge_gap_s = merge_gap_s
        self.windows: list[tuple[float, float]] = []
        self._open: tuple[float, float] | None = None  # the stretch still going on

    def add(self, t: NDArray[np.float64], d: NDArray[np.float64]) -> None:
        """Samples after every earlier one."""
        if not t.size:
            return
        active = np.abs(np.nan_to_num(d)) > DISTURBANCE_THRESHOLD_M_S2
        edges = np.diff(np.concatenate([[0], active.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
        if self._open is not None and not active[0]:
            self._close(*self._open)
            self._open = None
        for a, b in zip(starts, ends, strict=True):
            lo, hi = float(t[a]), float(t[b])
            if a == 0 and self._open is not None:
                lo, self._open = self._open[0], None
            if b == t.size - 1:
                self._open = (lo, hi)
            else:
                self._close(lo, hi)

    def _close(self, lo: float, hi: float) -> None:
        if self.windows and lo - self.windows[-1][1] <= self.merge_gap_s:
            self.windows[-1] = (self.windows[-1][0], hi)
        else:
            self.windows.append((lo, hi))

    def result(self) -> list[tuple[float, float]]:
        """The stretches (the one still going on at the end included)."""
        if self._open is not None:
            self._close(*self._open)
            self._open = None
        return list(self.windows)


class _RunSignals:
    """x, theta, u and the disturbance windows of one run, decimated while read."""

    def __init__(self, run: RunData, columns: int, window: tuple[float | None, float | None],
                 merge_gap_s: float = 0.05) -> None:
        self.run = run
        self.window = window
        state = TRUE_STATE if run.has(TRUE_STATE) else STATE_ESTIMATE
        self.topics: dict[str, str] = {}
        reading: dict[str, tuple[tuple[str, str], ...]] = {}
        if run.has(state):
            self.topics['state'] = run.topic_name(state)
            reading[run.topic_name(state)] = (('position', CART_JOINT),
                                              ('position', PENDULUM_JOINT))
        for key, topic in (('u', COMMAND), ('d', DISTURBANCE)):
            if run.has(topic):
                self.topics[key] = run.topic_name(topic)
                reading[run.topic_name(topic)] = (('linear', 'x'),)
        self.reader = ColumnReader(run, reading)
        self.columns = columns
        self.merge_gap_s = merge_gap_s
        self.signals = {key: MinMaxDecimator(columns) for key in ('x', 'theta', 'u')}
        self.disturbance = DisturbanceWindows(merge_gap_s)

    def read(self) -> None:
        """One pass over the bag (again in one piece should stamps go far back)."""
        for holdback in (DEFAULT_HOLDBACK_NS, None):
            self.signals = {key: MinMaxDecimator(self.columns) for key in ('x', 'theta', 'u')}
            self.disturbance = DisturbanceWindows(self.merge_gap_s)
            try:
                for piece in stamp_ordered(self.run, self.reader, holdback):
                    self._take(piece)
            except StampOrderError:
                continue
            return

    def _take(self, piece: Slice) -> None:
        origin = self.run.time_origin_ns
        for key, topic in self.topics.items():
            samples = piece.samples[topic]
            t = ((samples.stamp_ns - origin) * 1e-9).astype(np.float64)
            if key == 'd':
                self.disturbance.add(t, samples.values[:, 0])
                continue
            lo, hi = self.window
            mask = np.ones(t.size, dtype=bool)
            if lo is not None:
                mask &= t >= lo
            if hi is not None:
                mask &= t <= hi
            if key == 'state':
                self.signals['x'].add(t[mask], samples.values[mask, 0])
                self.signals['theta'].add(t[mask], samples.values[mask, 1])
            else:
                self.signals['u'].add(t[mask], samples.values[mask, 0])

    def has(self, key: str) -> bool:
        """Whether the run records the signal."""
        return ('state' if key in ('x', 'theta') else key) in self.topics


def disturbance_windows(run: RunData, *, merge_gap_s: float = 0.05) -> list[tuple[float, float]]:
    """(start, end) of the stretches where ``disturbance`` is nonzero (run time, s)."""
    if not run.has(DISTURBANCE):
        return []
    signals = _RunSignals(run, 1, (None, None), merge_gap_s)
    signals.read()
    return signals.disturbance.result()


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

    Raises
    ------
    BagError
        If the folder cannot be created or a bag cannot be read.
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
    columns = int(FIGURE_SIZE_IN[0] * dpi)
    signals = [_RunSignals(run, columns, window or (None, None)) for run in runs]
    for item in signals:
        item.read()
    shades = _merge_windows(w for item in signals for w in item.disturbance.result())
    written: list[Path] = []
    for stem, key, label, title in FIGURES:
        fig, ax = plt.subplots(figsize=FIGURE_SIZE_IN, layout='constrained')
        _draw(ax, signals, shades, key, label)
        ax.set_xlabel('time t (s)')
        ax.set_title(title)
        written.append(_save(fig, out / f'{stem}.png', dpi))
    fig, axes = plt.subplots(3, 1, figsize=OVERVIEW_SIZE_IN, sharex=True, layout='constrained')
    for ax, (_, key, label, title) in zip(axes, FIGURES, strict=True):
        _draw(ax, signals, shades, key, label)
        ax.set_title(title, fontsize='medium')
    axes[-1].set_xlabel('time t (s)')
    written.append(_save(fig, out / 'overview.png', dpi))
    return written


def _draw(ax: Any, signals: Sequence[_RunSignals], shades: list[tuple[float, float]],
          key: str, label: str) -> None:
    for item in signals:
        if item.has(key):
            t, y = item.signals[key].points()
            ax.plot(t, y, linewidth=1.0, label=_legend(item.run))
    for i, (a, b) in enumerate(shades):
        ax.axvspan(a, b, color='tab:orange', alpha=0.15,
                   label='disturbance $d_m \\neq 0$' if i == 0 else None)
    ax.set_ylabel(label)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize='small')


def _save(fig: Any, path: Path, dpi: int) -> Path:
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path, dpi=dpi)
    except OSError as err:
        msg = f'cannot write figure {path}: {err}'
        raise BagError(msg) from err
    finally:
        plt.close(fig)
    return path


def _legend(run: RunData) -> str:
    meta = run.metadata
    controller = metadata_text(meta, 'controller_type', 'controller')
    parts = [run.name]
    details = []
    if controller:
        details.append(controller.upper())
        alpha = metadata_number(meta, 'alpha')
        if controller.lower() == 'smc' and alpha is not None:
            details.append(f'α={alpha:g}')
    mode = metadata_text(meta, 'mode')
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
