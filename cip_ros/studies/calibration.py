"""Calibration of the simulated rig against the paper's published numbers.

What is fitted: a few unknown rig parameters (``effects.*``, ``plant.*``), each within a
stated, physically plausible bound (:data:`DEFAULT_BOUNDS`). Against what: IAE_x,
IAE_theta and IAC of the five stabilisation runs (Table II ILQR and SMC alpha 0.7, Table
III alpha 0.3, 0.5, 0.9) and the ILQR's 0.07 m overshoot after the step at 30 s (Section
IV), each computed as the rig computes it, from the encoder readings, with the graph's
sensor and estimator models (quantised encoders, the Kalman filter).

How: the objective is the mean squared log ratio sim / paper over the targets (a relative
error that treats too high and too low alike); a run that falls scores as a factor of 10
off on each of its targets. The encoder runs are chaotic (1e-12 rad on theta_0 moves the
50 s IAE_x by up to 10 %), so every score averages runs whose initial angle differs by
``PERTURBATION_RAD`` steps and whose noise seeds differ; the same perturbations are used
for every candidate (common random numbers), so the objective is a deterministic,
if rugged, function. Stage 1 scores a scrambled Sobol sample of the bounds (one
perturbation each, all in one parallel batch); stage 2 runs Nelder-Mead (derivative-free,
tolerant of the ruggedness at its simplex size) from the best of them in the bounds'
unit cube, integer parameters held at the stage-1 value, with more perturbations.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
import math
import time
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import qmc

from cip_ros.core.config import ALL_SPECS, Config
from cip_ros.core.errors import ConfigError
from cip_ros.core.paper import TABLE_II, TABLE_III
from cip_ros.core.scenarios import Scenario
from cip_ros.studies.engine import Engine, Progress, Row, RunSpec

PERTURBATION_RAD = 1e-9
"""Step of the initial angle between the runs one score averages (rad)."""
FALL_LOG_ERROR = math.log(10.0)
"""The log error a target of a run that fell or failed counts as."""
ILQR_STEP_OVERSHOOT_M = 0.07
"""Section IV: after the step d_m = 0.08 m/s^2 at 30 s the ILQR overshoots by 0.07 m."""
METRIC_NAMES = {'iae_x': 'IAE_x', 'iae_theta': 'IAE_theta', 'iac': 'IAC',
                'window_peak_cart_m': 'peak |x| 30-50 s'}


@dataclass(frozen=True)
class Bound:
    """A fitted parameter: flat name, bounds, whether it is whole, and why these bounds."""

    name: str
    low: float
    high: float
    reason: str
    integer: bool = False

    def value(self, unit: float) -> float | int:
        """The parameter at ``unit`` in [0, 1] of its range (rounded if whole)."""
        unit = min(max(unit, 0.0), 1.0)
        value = self.low + unit * (self.high - self.low)
        return int(round(value)) if self.integer else value


DEFAULT_BOUNDS = (
    Bound('effects.tip_mass_kg', 0.0, 0.15,
          'the paper\'s "several nuts" on the tip: M8 to M12 nuts weigh 5 to 17 g; up to '
          'nine of the largest'),
    Bound('effects.drive_lag_s', 0.0, 0.03,
          "belt compliance and the rotor's load angle: a GT2 belt on a 0.8 kg cart and a "
          'microstepped NEMA 23 motor resonate at some 30 to 100 Hz; as a first-order lag, '
          'at most ~30 ms'),
    Bound('effects.actuation_delay_samples', 0.0, 4.0,
          'the controller output reaches the microstep driver as a pulse frequency set at '
          'the next sample or PWM period: 0 to 4 samples', integer=True),
    Bound('effects.pendulum_noise_counts', 0.0, 1.0,
          "a magnetic encoder's transition jitter: at most about one count"),
    Bound('plant.damping_n_m_s', 0.0, 0.01,
          'viscous pivot loss: from a free ball bearing (1e-4) to a damping ratio of ~4 % on '
          'the hanging pendulum (0.01)'),
)
"""The parameters fitted by default, with the reason for their bounds."""
ESTIMATOR_BOUND = Bound(
    'estimator.pendulum_accel_noise_rad_s2', 0.02, 3.0,
    "not the plant's: the paper does not say how the rig estimated the velocities; this "
    "stands for the bandwidth of its estimate (the graph's Kalman filter has 0.1)")
"""Fitted with ``calibrate --fit-estimator``, to see how much of the gap the estimate explains."""


@dataclass(frozen=True)
class Experiment:
    """One run of the paper: scenario, controller, alpha, length and the window of a peak."""

    key: str
    scenario: str
    controller_type: str
    alpha: float
    duration_s: float
    window_s: tuple[float, float] | None = None


@dataclass(frozen=True)
class Target:
    """A published number: which experiment, which column, its value."""

    experiment: str
    metric: str
    paper: float

    @property
    def label(self) -> str:
        """E.g. ``smc alpha 0.3 IAC``."""
        return f'{self.experiment.replace("_", " alpha ", 1)} {METRIC_NAMES[self.metric]}' \
            if self.experiment.startswith('smc') else \
            f'{self.experiment.replace("_", " ")} {METRIC_NAMES[self.metric]}'


def paper_experiments() -> tuple[Experiment, ...]:
    """The five stabilisation runs of Tables II-III and the ILQR disturbance run to 50 s."""
    runs = [Experiment('ilqr', 'stabilization', 'ilqr', 0.7, 50.0)]
    runs += [Experiment(f'smc_{a:g}', 'stabilization', 'smc', a, 50.0) for a in TABLE_III]
    runs.append(Experiment('ilqr_step', 'disturbance', 'ilqr', 0.7, 50.0, (30.0, 50.0)))
    return tuple(runs)


def paper_targets() -> tuple[Target, ...]:
    """The 15 table cells and the ILQR's overshoot."""
    cells = [Target('ilqr', m, TABLE_II['ilqr'][m]) for m in ('iae_x', 'iae_theta', 'iac')]
    for alpha, row in TABLE_III.items():
        cells += [Target(f'smc_{alpha:g}', m, row[m]) for m in ('iae_x', 'iae_theta', 'iac')]
    cells.append(Target('ilqr_step', 'window_peak_cart_m', ILQR_STEP_OVERSHOOT_M))
    return tuple(cells)


@dataclass(frozen=True)
class Setup:
    """What a calibration compares: the runs, the numbers, the parameters, the base."""

    base: Config
    scenarios: Mapping[str, Scenario]
    experiments: tuple[Experiment, ...] = field(default_factory=paper_experiments)
    targets: tuple[Target, ...] = field(default_factory=paper_targets)
    bounds: tuple[Bound, ...] = DEFAULT_BOUNDS
    sensors: str = 'encoders'

    def __post_init__(self) -> None:
        for b in self.bounds:
            if b.name not in ALL_SPECS:
                raise ConfigError(f'cannot fit {b.name!r}: not a parameter')
            if not b.low < b.high:
                raise ConfigError(f'{b.name}: bounds [{b.low:g}, {b.high:g}] are empty')
        keys = {e.key for e in self.experiments}
        for t in self.targets:
            if t.experiment not in keys:
                raise ConfigError(f'target {t.label!r} has no experiment {t.experiment!r}')
            if not t.paper > 0.0:
                raise ConfigError(f'target {t.label!r}: {t.paper!r} must be > 0')
        for e in self.experiments:
            if e.scenario not in self.scenarios:
                raise ConfigError(f'experiment {e.key!r}: no scenario {e.scenario!r}')

    def only(self, experiment_keys: Sequence[str]) -> Setup:
        """The same calibration with only these experiments and their targets."""
        keep = set(experiment_keys)
        return replace(self, experiments=tuple(e for e in self.experiments if e.key in keep),
                       targets=tuple(t for t in self.targets if t.experiment in keep))


@dataclass(frozen=True)
class Score:
    """A candidate's objective and the mean simulated value of every target."""

    objective: float
    values: dict[str, float]
    """Target label -> mean over the perturbations (NaN where runs fell)."""
    per_run_objective: tuple[float, ...]
    """The objective of each perturbation on its own (the spread shows the noise)."""
    fell: int


def parameters(bounds: Sequence[Bound], unit: Sequence[float]) -> dict[str, float | int]:
    """Flat parameter values of a point of the unit cube."""
    return {b.name: b.value(u) for b, u in zip(bounds, unit, strict=True)}


def _specs(setup: Setup, params: Mapping[str, Any], perturbations: int) -> list[RunSpec]:
    specs = []
    for e in setup.experiments:
        scenario = setup.scenarios[e.scenario]
        for i in range(perturbations):
            overrides = (*params.items(), ('controller_type', e.controller_type),
                         ('alpha', e.alpha), ('effects.seed', i),
                         ('initial.theta_rad', scenario.initial_state[2] + i * PERTURBATION_RAD))
            specs.append(RunSpec(setup.base, scenario, overrides, setup.sensors, e.duration_s,
                                 e.window_s, (('experiment', e.key), ('perturbation', i))))
    return specs


def _log_errors(setup: Setup, rows: Sequence[Row]) -> list[float]:
    by_key = {r['experiment']: r for r in rows}
    out = []
    for t in setup.targets:
        row = by_key[t.experiment]
        value = float(row[t.metric])
        ok = row['balanced'] == 1.0 and math.isfinite(value) and value > 0.0
        out.append(math.log(value / t.paper) if ok else FALL_LOG_ERROR)
    return out


def score_rows(setup: Setup, rows: Sequence[Row], perturbations: int) -> Score:
    """The Score of one candidate from its runs (``perturbations`` per experiment)."""
    per_run = []
    for i in range(perturbations):
        errors = _log_errors(setup, [r for r in rows if r['perturbation'] == i])
        per_run.append(float(np.mean(np.square(errors))))
    values: dict[str, float] = {}
    squared = []
    for t in setup.targets:
        runs = [r for r in rows if r['experiment'] == t.experiment]
        ok = all(r['balanced'] == 1.0 for r in runs)
        mean = float(np.mean([float(r[t.metric]) for r in runs])) if ok else math.nan
        values[t.label] = mean
        fine = ok and math.isfinite(mean) and mean > 0.0
        squared.append(math.log(mean / t.paper) ** 2 if fine else FALL_LOG_ERROR**2)
    fell = sum(1 for r in rows if r['balanced'] != 1.0)
    return Score(float(np.mean(squared)), values, tuple(per_run), fell)


class Evaluator:
    """Scores candidates on an Engine, counting runs; remembers every score."""

    def __init__(self, setup: Setup, engine: Engine, progress: Progress | None = None) -> None:
        self.setup = setup
        self.engine = engine
        self.progress = progress
        self.runs = 0
        self.history: list[tuple[dict[str, float | int], Score]] = []

    def many(self, candidates: Sequence[Mapping[str, Any]], perturbations: int,
             setups: Sequence[Setup] | None = None) -> list[list[Score]]:
        """Scores of each candidate (one batch of runs) under each of ``setups``."""
        setups = list(setups or [self.setup])
        specs = [s for c in candidates for s in _specs(self.setup, c, perturbations)]
        rows = self.engine.map(specs, self.progress)
        self.runs += len(rows)
        per = len(self.setup.experiments) * perturbations
        out = []
        for i, c in enumerate(candidates):
            chunk = rows[i * per:(i + 1) * per]
            scores = [score_rows(s, [r for r in chunk if r['experiment'] in
                                     {e.key for e in s.experiments}], perturbations)
                      for s in setups]
            self.history.append((dict(c), scores[0]))
            out.append(scores)
        return out

    def one(self, candidate: Mapping[str, Any], perturbations: int) -> Score:
        """Score of one candidate."""
        return self.many([candidate], perturbations)[0][0]


@dataclass(frozen=True)
class Fit:
    """The result of one calibration."""

    params: dict[str, float | int]
    score: Score
    stage1_best: dict[str, float | int]
    stage1_objective: float
    evaluations: int
    runs: int
    wall_s: float


def sobol_stage(evaluator: Evaluator, setups: Sequence[Setup], samples: int,
                seed: int) -> list[list[tuple[dict[str, float | int], Score]]]:
    """Stage 1: a scrambled Sobol sample of the unit cube, scored under each setup."""
    bounds = evaluator.setup.bounds
    unit = qmc.Sobol(len(bounds), scramble=True, seed=seed).random(samples)
    candidates = [parameters(bounds, u) for u in unit]
    scores = evaluator.many(candidates, 1, setups)
    return [[(c, s[j]) for c, s in zip(candidates, scores, strict=True)]
            for j in range(len(setups))]


def nelder_mead_stage(setup: Setup, evaluator: Evaluator, start: Mapping[str, float | int],
                      perturbations: int, iterations: int,
                      step: float = 0.15) -> tuple[dict[str, float | int], Score, int]:
    """Stage 2: Nelder-Mead over the continuous parameters from ``start``, in unit coordinates.

    Returns the best parameters, their score and the number of evaluations. Points outside
    the cube are clipped to it and pay the squared distance as a penalty.
    """
    bounds = setup.bounds
    free = [i for i, b in enumerate(bounds) if not b.integer]
    x0 = np.array([(float(start[bounds[i].name]) - bounds[i].low)
                   / (bounds[i].high - bounds[i].low) for i in free])
    fixed = dict(start)
    best: list[Any] = [None, None]
    count = [0]
    local = Evaluator(setup, evaluator.engine, evaluator.progress)

    def objective(x: np.ndarray) -> float:
        clipped = np.clip(x, 0.0, 1.0)
        params = dict(fixed)
        for i, u in zip(free, clipped, strict=True):
            params[bounds[i].name] = bounds[i].value(float(u))
        score = local.one(params, perturbations)
        count[0] += 1
        penalty = float(np.sum((x - clipped) ** 2))
        if best[1] is None or score.objective < best[1].objective:
            best[0], best[1] = params, score
        return score.objective + penalty

    if free:
        simplex = np.vstack([x0] + [x0 + step * (1 if x0[k] < 0.5 else -1) * np.eye(len(free))[k]
                                    for k in range(len(free))])
        minimize(objective, x0, method='Nelder-Mead',
                 options={'maxfev': iterations, 'initial_simplex': simplex, 'xatol': 1e-3,
                          'fatol': 1e-4})
    else:
        objective(x0)
    evaluator.runs += local.runs
    return best[0], best[1], count[0]


def calibrate(setup: Setup, engine: Engine, *, samples: int = 32, iterations: int = 40,
              perturbations: int = 2, seed: int = 1, held_out: Sequence[str] = (),
              progress: Progress | None = None,
              log: Callable[[str], None] = print) -> tuple[Fit, Fit | None]:
    """Fit ``setup`` (and, with ``held_out``, a second fit without those experiments).

    Both fits share stage 1 (the held-out one is scored on its own targets only) and run
    their own stage 2. Returns (full fit, held-out fit or None).
    """
    start = time.perf_counter()
    evaluator = Evaluator(setup, engine, progress)
    training = setup.only([e.key for e in setup.experiments if e.key not in held_out]) \
        if held_out else None
    setups = [setup] + ([training] if training is not None else [])
    stage1 = sobol_stage(evaluator, setups, samples, seed)
    log(f'stage 1: {samples} Sobol points scored ({evaluator.runs} runs, '
        f'{time.perf_counter() - start:.0f} s)')
    fits: list[Fit] = []
    for s, scored in zip(setups, stage1, strict=True):
        begin, runs_before = time.perf_counter(), evaluator.runs
        first, first_score = min(scored, key=lambda cs: cs[1].objective)
        params, score, count = nelder_mead_stage(s, evaluator, first, perturbations, iterations)
        fits.append(Fit(params, score, first, first_score.objective, samples + count,
                        evaluator.runs - runs_before, time.perf_counter() - begin))
        log(f'stage 2 ({len(s.experiments)} experiments): objective '
            f'{first_score.objective:.4f} -> {score.objective:.4f} in {count} evaluations '
            f'({time.perf_counter() - start:.0f} s)')
    return fits[0], (fits[1] if len(fits) > 1 else None)
