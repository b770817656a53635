"""Figures of a sweep's table: heat maps over two grid axes, lines over one, balance shares.

Each figure shows the mean of a column over the runs that share the plotted parameters
(other axes and Monte Carlo draws averaged); runs that failed or fell are left out of the
means and counted in the balance share.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import math
from pathlib import Path
from typing import Any

import numpy as np

from cip_ros.studies.grid import Axis, Sampled

LABELS = {'iae_x': 'IAE_x (m s)', 'iae_theta': 'IAE_theta (rad s)', 'iac': 'IAC (m/s)',
          'balanced': 'share of runs that balance'}
"""Columns drawn, and their axis labels."""
SHARE_BINS = 8
"""Bins of a sampled parameter in the balance-share figure."""


def _pyplot() -> Any:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _mean(rows: Sequence[Mapping[str, Any]], column: str) -> float:
    if column == 'balanced':
        values = [float(r['balanced']) for r in rows]
    else:
        values = [float(r[column]) for r in rows if r['balanced'] == 1.0
                  and math.isfinite(float(r[column]))]
    return float(np.mean(values)) if values else math.nan


def sweep_figures(rows: Sequence[Mapping[str, Any]], axes: Sequence[Axis],
                  sampled: Sequence[Sampled], out: Path) -> list[Path]:
    """Write the figures that fit the sweep's shape into ``out``; their paths."""
    numeric = [a for a in axes if _numeric(a.values) and len(a.values) > 1]
    written: list[Path] = []
    if len(numeric) >= 2:
        written += [_heat_map(rows, numeric[0], numeric[1], column, out) for column in LABELS]
    elif len(numeric) == 1:
        written.append(_lines(rows, numeric[0], out))
    if sampled:
        written.append(_balance_share(rows, sampled[0], out))
    return written


def _heat_map(rows: Sequence[Mapping[str, Any]], x: Axis, y: Axis, column: str,
              out: Path) -> Path:
    plt = _pyplot()
    grid = np.full((len(y.values), len(x.values)), math.nan)
    for i, yv in enumerate(y.values):
        for j, xv in enumerate(x.values):
            grid[i, j] = _mean([r for r in rows if r[x.name] == xv and r[y.name] == yv], column)
    fig, ax = plt.subplots(figsize=(6.0, 4.5))
    image = ax.imshow(grid, origin='lower', aspect='auto', cmap='viridis')
    ax.set_xticks(range(len(x.values)), [f'{v:g}' for v in x.values])
    ax.set_yticks(range(len(y.values)), [f'{v:g}' for v in y.values])
    ax.set_xlabel(x.name)
    ax.set_ylabel(y.name)
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            if math.isfinite(grid[i, j]):
                ax.text(j, i, f'{grid[i, j]:.3g}', ha='center', va='center', color='w',
                        fontsize=8)
    fig.colorbar(image, ax=ax, label=LABELS[column])
    ax.set_title(f'{LABELS[column]} over {x.name} x {y.name}')
    fig.tight_layout()
    path = out / f'heatmap_{column}.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _lines(rows: Sequence[Mapping[str, Any]], x: Axis, out: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(len(LABELS), 1, figsize=(6.0, 7.5), sharex=True)
    for ax, column in zip(axes, LABELS, strict=True):
        ax.plot(x.values, [_mean([r for r in rows if r[x.name] == v], column)
                           for v in x.values], 'o-')
        ax.set_ylabel(LABELS[column], fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel(x.name)
    fig.tight_layout()
    path = out / f'lines_{x.name}.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _balance_share(rows: Sequence[Mapping[str, Any]], parameter: Sampled, out: Path) -> Path:
    plt = _pyplot()
    values = np.array([float(r[parameter.name]) for r in rows])
    balanced = np.array([float(r['balanced']) for r in rows])
    edges = np.linspace(values.min(), values.max(), SHARE_BINS + 1)
    if edges[0] == edges[-1]:
        edges = np.array([edges[0] - 0.5, edges[0] + 0.5])
    which = np.clip(np.digitize(values, edges) - 1, 0, len(edges) - 2)
    shares = [float(balanced[which == b].mean()) if np.any(which == b) else math.nan
              for b in range(len(edges) - 1)]
    counts = [int(np.sum(which == b)) for b in range(len(edges) - 1)]
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    centres = 0.5 * (edges[:-1] + edges[1:])
    ax.bar(centres, shares, width=0.9 * (edges[1] - edges[0]))
    for c, s, n in zip(centres, shares, counts, strict=True):
        if math.isfinite(s):
            ax.text(c, s, f'{n}', ha='center', va='bottom', fontsize=8)
    ax.set_ylim(0.0, 1.05)
    ax.set_xlabel(parameter.name)
    ax.set_ylabel('share of runs that balance (runs per bin on top)')
    ax.set_title(f'Balance under {parameter.name} ~ {parameter.distribution}'
                 f'({parameter.a:g}, {parameter.b:g})')
    fig.tight_layout()
    path = out / 'balance_share.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
