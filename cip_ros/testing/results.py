"""What a recorded run of the graph shows, read from its bag, with assertions that say why.

:class:`RunResult` is the project's own analysis of a bag (cip_ros.analysis) in the words
a test asserts with: whether the pendulum stayed up, the paper's indices, the peak cart
excursion, settling times, command latency, dropped samples, the controller's trips and
their reasons. Its ``assert_*`` methods fail with the index, the value, the limit and the
bag's path, which is kept for inspection. ROS-free.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any

from cip_ros.analysis import analyze_run, load_run
from cip_ros.analysis.indices import RunAnalysis
from cip_ros.core.config import Config, load_config
from cip_ros.graph.topics import DIAGNOSTICS, JOINT_POSITIONS, TRUE_STATE

INDICES = ('iae_x', 'iae_theta', 'iac', 'peak_cart_m', 'peak_angle_rad',
           'settling_time_x_s', 'settling_time_theta_s')
"""The figures :meth:`RunResult.index` knows (the paper's eqs. 22-24 and the response)."""


class RunFailedError(AssertionError):
    """A run did not do what the test asked; the message names the figure and the bag."""


RunFailure = RunFailedError
"""The name tests read best with (``pytest.raises(RunFailure)``)."""


@dataclass(frozen=True)
class Trip:
    """The controller disarmed itself: when (s of the run's clock) and why."""

    time_s: float
    reason: str


@dataclass(frozen=True)
class RunResult:
    """One recorded run: its bag, the analysis of it, and what ended it.

    Attributes
    ----------
    bag : Path
        The bag folder (kept after the test).
    analysis : RunAnalysis
        The project's analysis of the bag (cip_ros.analysis.analyze_run).
    exit_code : int
        The graph process's (0: the scenario ran to its end).
    log : str
        What the graph's processes printed.
    fall_angle_rad : float
        The pendulum counts as fallen beyond this (the run's safety.fall_angle_rad).
    """

    bag: Path
    analysis: RunAnalysis
    exit_code: int
    log: str
    fall_angle_rad: float
    max_angle_rad: float
    trips: tuple[Trip, ...]

    @classmethod
    def read(cls, bag: Path, exit_code: int, log: str, config: Config | None = None
             ) -> RunResult:
        """Analyse a bag of the graph (the state from the ground truth when recorded)."""
        run = load_run(bag)
        recorded = any(t.endswith(f'/{TRUE_STATE.name}') for t in run.catalogue)
        state = None if recorded else JOINT_POSITIONS.name
        analysis = analyze_run(run, state=state)
        series = run.series(state or TRUE_STATE.name)
        angles = series.column('position', 'pendulum')
        config = config or Config()
        return cls(bag, analysis, exit_code, log, config.safety.fall_angle_rad,
                   float(abs(angles).max()) if angles.size else math.nan, _trips(bag))

    # What a test asks --------------------------------------------------------------------
    @property
    def balanced(self) -> bool:
        """The run ended normally, the pendulum never passed the fall angle, no trip."""
        return (self.exit_code == 0 and not self.trips
                and self.max_angle_rad < self.fall_angle_rad)

    def index(self, name: str) -> float:
        """One of INDICES over the analysis window (m s, rad s, m/s, m, rad, s)."""
        if name not in INDICES:
            raise KeyError(f'{name!r} is not one of {", ".join(INDICES)}')
        return float(getattr(self.analysis.metrics, name))

    @property
    def dropped_samples(self) -> int:
        """Encoder samples missing from the bag's stamp sequence."""
        return self.analysis.dropped_samples

    @property
    def command_latency_ms(self) -> tuple[float, float] | None:
        """Median and p99 of encoder sample -> stepper command (real time; None in sim time)."""
        end = self.analysis.end_to_end
        return None if end is None else (end.median_ms, end.p99_ms)

    def compare(self, other: RunResult) -> dict[str, tuple[float, float, float]]:
        """Each index of this run and of ``other``, and their ratio (this / other)."""
        out = {}
        for name in INDICES:
            a, b = self.index(name), other.index(name)
            out[name] = (a, b, a / b if b not in (0.0,) and math.isfinite(b) else math.nan)
        return out

    # Assertions ----------------------------------------------------------------------------
    def _fail(self, what: str) -> RunFailedError:
        tail = '\n'.join(self.log.strip().splitlines()[-8:])
        return RunFailedError(f'{what} (bag kept at {self.bag})' + (f'\n{tail}' if tail else ''))

    def assert_balanced(self) -> None:
        """Fail unless :attr:`balanced`, saying which rule the run broke."""
        if self.exit_code != 0:
            raise self._fail(f'the run ended with exit code {self.exit_code}')
        if self.trips:
            trip = self.trips[0]
            raise self._fail(f'the controller tripped at {trip.time_s:.3f} s: {trip.reason}')
        if not self.max_angle_rad < self.fall_angle_rad:
            raise self._fail(f'the pendulum fell: |theta| reached {self.max_angle_rad:.3f} rad '
                             f'>= safety.fall_angle_rad = {self.fall_angle_rad:g} rad')

    def assert_below(self, name: str, limit: float) -> None:
        """Fail unless the index ``name`` is below ``limit``, naming both."""
        value = self.index(name)
        if not value < limit:
            raise self._fail(f'{name} = {value:.6g} is not below the limit {limit:g}')


def _trips(bag: Path) -> tuple[Trip, ...]:
    """The controller's trips, from its /diagnostics reports (state and reason)."""
    from rosbags.highlevel import AnyReader
    trips: list[Trip] = []
    count = 0
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == DIAGNOSTICS.name]
        start = None
        for conn, log_ns, raw in reader.messages(connections=connections):
            start = log_ns if start is None else start
            array: Any = reader.deserialize(raw, conn.msgtype)
            for status in array.status:
                if not status.name.startswith('controller:'):
                    continue
                values = {kv.key: kv.value for kv in status.values}
                seen = int(values.get('trips', '0') or 0)
                if seen > count:
                    trips.append(Trip((log_ns - start) * 1e-9, values.get('reason', '')))
                    count = seen
    return tuple(trips)


def config_of(files: list[Path], parameters: dict[str, Any]) -> Config:
    """The configuration a run's nodes read: its parameter files, then its overrides."""
    from cip_ros.core.config import from_flat
    config = Config()
    for path in files:
        config = load_config(path, config)
    return from_flat(parameters, config)
