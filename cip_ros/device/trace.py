"""The virtual device's trace: one CSV line per tick of what it did (``virtual_rig --trace``).

Tests and benchmarks read what the device did from here, on the device's own clock,
independently of what the host says about it: stops and their times, excursions of the
true state, which ticks applied a command and how long that command took to arrive
(``command_rx_us`` minus the ``t_us`` of the STATE it answers, spec 7.6).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple


class TraceRow(NamedTuple):
    """One tick of the device.

    The true state latched at ``t_us``, the rate from then to the next tick, the steps
    issued by then, and the mode, status, faults and command fields of the tick's STATE.
    """

    tick: int
    t_us: int
    x_m: float
    x_dot_m_s: float
    theta_rad: float
    theta_dot_rad_s: float
    rate_millisteps_s: int
    steps_total: int
    mode: int
    status: int
    faults: int
    command_seq: int
    command_rx_us: int
    command_state_t_us: int
    """``t_us`` of the STATE the applied COMMAND answers (0: unknown)."""


HEADER = ','.join(TraceRow._fields) + '\n'
_FLOATS = frozenset({'x_m', 'x_dot_m_s', 'theta_rad', 'theta_dot_rad_s'})
_KINDS = [float if f in _FLOATS else int for f in TraceRow._fields]


def parse_row(line: str) -> TraceRow:
    """A trace line as a row (ValueError for a line of another shape)."""
    parts = line.split(',')
    if len(parts) != len(TraceRow._fields):
        raise ValueError(f'trace line {line!r} has {len(parts)} columns, not '
                         f'{len(TraceRow._fields)}')
    return TraceRow._make(kind(p) for kind, p in zip(_KINDS, parts, strict=True))


class TraceFollower:
    """Reads the rows a running virtual_rig has added to its trace since the last call."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.position = 0
        self.last: TraceRow | None = None

    def new_rows(self) -> list[TraceRow]:
        """Complete lines written since the last call (none while the file is missing)."""
        try:
            with self.path.open() as handle:
                handle.seek(self.position)
                text = handle.read()
        except FileNotFoundError:
            return []
        cut = text.rfind('\n') + 1
        self.position += cut
        rows = [parse_row(line) for line in text[:cut].splitlines() if line + '\n' != HEADER]
        if rows:
            self.last = rows[-1]
        return rows
