"""``calibrate``: fit the simulated rig's unknown parameters to the paper's published numbers.

Examples
--------
    calibrate                               # fit, write config/rig_like.yaml and the report
    calibrate --samples 16 --iterations 12 --out reports/quick --config-dir /tmp/cfg

It fits the parameters of ``cip_ros.studies.calibration.DEFAULT_BOUNDS`` (each within a
stated bound) to IAE_x, IAE_theta and IAC of the paper's five stabilisation runs and the
ILQR's overshoot after the step at 30 s, then fits again without the alpha 0.5 and 0.7 runs
and predicts them (the held-out check). It writes ``rig_like.yaml`` (a ROS parameters file
with only what differs from config/cip_ros.yaml) and ``nuts_on_tip.yaml`` (the tip mass
alone) into ``--config-dir``, and ``calibration.md`` / ``calibration.json`` into ``--out``.
Exit codes: 0 done, 2 bad arguments or configuration, 130 or 143 stopped by SIGINT or
SIGTERM (within a second; nothing written, the folders as they were).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import replace
import json
import logging
import math
import os
from pathlib import Path
import sys
import time
from typing import Any, NamedTuple

from cip_ros.core.config import Config, to_flat
from cip_ros.core.errors import CipError, ConfigError
from cip_ros.core.paths import check_output_folder, make_output_folder
from cip_ros.core.scenarios import config_dir, load_scenarios
from cip_ros.studies.calibration import (
    calibrate,
    DEFAULT_BOUNDS,
    ESTIMATOR_BOUND,
    Evaluator,
    Fit,
    PERTURBATION_RAD,
    Score,
    Setup,
)
from cip_ros.studies.engine import Engine, ProgressLine
from cip_ros.tools import stopping
from cip_ros.tools.arguments import (
    duration,
    period,
    seed,
    workers,
)
from cip_ros.tools.stopping import folders_made, Outputs
from cip_ros.tools.sweep import base_config

HELD_OUT = ('smc_0.5', 'smc_0.7')
"""The experiments the held-out fit leaves out and then predicts."""
GOAL_TABLE = 0.25
GOAL_HELD_OUT = 0.30
GOAL_ALPHA_RATIO = 2.0
PAPER_ALPHA_RATIO = 0.3160 / 0.1060
SIGNIFICANT = 3
"""Significant digits the fitted values are written (and finally evaluated) with."""


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``calibrate``."""
    parser = argparse.ArgumentParser(prog='calibrate', description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog='\n'.join(__doc__.splitlines()[2:]))
    parser.add_argument('--samples', type=int, default=32,
                        help='stage 1: Sobol points (default 32)')
    parser.add_argument('--iterations', type=int, default=24,
                        help='stage 2: Nelder-Mead evaluations per fit (default 24)')
    parser.add_argument('--perturbations', type=int, default=2,
                        help='runs per experiment a stage-2 score averages (default 2)')
    parser.add_argument('--final-perturbations', type=int, default=4,
                        help='runs per experiment of the reported numbers (default 4)')
    parser.add_argument('--seed', type=seed, default=1, help='Sobol scrambling seed')
    parser.add_argument('--params', action='append', default=[], metavar='FILE',
                        help='parameters file over config/cip_ros.yaml (repeatable)')
    parser.add_argument('--out', default='reports/calibration', help='report folder')
    parser.add_argument('--config-dir', default=None,
                        help='where rig_like.yaml and nuts_on_tip.yaml go (default: config/)')
    parser.add_argument('--no-held-out', action='store_true', help='skip the held-out fit')
    parser.add_argument('--fit-estimator', action='store_true',
                        help="also fit estimator.pendulum_accel_noise_rad_s2 (the rig's "
                             'velocity estimate, not a plant parameter); the parameters files '
                             'then go to --out unless --config-dir is given')
    parser.add_argument('--duration', type=duration(50.0),
                        help='shorten every experiment (s): for trying the tool out only, the '
                             "paper's numbers are for 50 s")
    parser.add_argument('--workers', type=workers, help='local processes (default: every core)')
    parser.add_argument('--scheduler', metavar='ADDRESS', help='Dask scheduler address')
    parser.add_argument('--progress', type=period, default=30.0,
                        help='seconds between progress lines (default 30)')
    return parser


def _check(args: argparse.Namespace) -> None:
    for name, low in (('samples', 1), ('iterations', 1), ('perturbations', 1),
                      ('final_perturbations', 1)):
        if getattr(args, name) < low:
            raise ConfigError(f'--{name.replace("_", "-")} {getattr(args, name)} must be at '
                              f'least {low}')


def _config_target(args: argparse.Namespace) -> Path:
    """Where rig_like.yaml and nuts_on_tip.yaml go."""
    if args.config_dir:
        return Path(args.config_dir)
    return Path(args.out) if args.fit_estimator else config_dir()


def rounded(params: Mapping[str, float | int]) -> dict[str, float | int]:
    """Fitted values to SIGNIFICANT digits (whole ones stay whole)."""
    return {k: v if isinstance(v, int) else float(f'{v:.{SIGNIFICANT}g}')
            for k, v in params.items()}


def differing(base: Config, params: Mapping[str, Any]) -> dict[str, Any]:
    """The parameters whose value differs from ``base``."""
    flat = to_flat(base)
    return {k: v for k, v in params.items() if flat[k] != v}


def params_yaml(values: Mapping[str, Any], header: Sequence[str]) -> str:
    """A ROS 2 parameters file (``/**``) holding ``values`` (flat names), nested by section."""
    sections: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        section, _, key = name.rpartition('.')
        sections.setdefault(section, {})[key] = value
    lines = [f'# {h}' if h else '#' for h in header] + ['/**:', '  ros__parameters:']
    for section, items in sections.items():
        indent = '    '
        if section:
            lines.append(f'    {section}:')
            indent = '      '
        lines += [f'{indent}{k}: {v!r}' for k, v in items.items()]
    return '\n'.join(lines) + '\n'


def _relative(sim: float, paper: float) -> float:
    return sim / paper - 1.0 if math.isfinite(sim) else math.nan


def _pct(value: float) -> str:
    return f'{100 * value:+.0f} %' if math.isfinite(value) else 'fell'


def report(setup: Setup, fit: Fit, final: Score, default: Score, held: Fit | None,
           held_score: Score | None, context: Mapping[str, Any]) -> str:
    """The Markdown report. Long because it is one page of sections written in order."""
    lines = ['# Calibration of the simulated rig against the paper', '',
             f'`{context["command"]}`: {context["wall_s"]:.0f} s wall time on '
             f'{context["workers"]}, {context["runs"]} runs of {context["duration_s"]:g} s '
             f'(load average {context["load_before"]:.1f} at the start, '
             f'{context["load_after"]:.1f} at the end, on {os.cpu_count()} cores).', '',
             '## Method', '',
             "Each score runs the paper's experiments offline with the graph's sensor and "
             'estimator models (quantised encoders, the Kalman filter) and computes the '
             'indices from the encoder readings, as the rig does. Objective: the mean squared '
             "log ratio simulation / paper over the 16 targets (15 table cells and the ILQR's "
             '0.07 m overshoot after the step at 30 s); a run that falls counts as a factor '
             'of 10 off. The encoder runs are chaotic, so every score averages runs whose '
             f'initial angle differs by {PERTURBATION_RAD:g} rad steps and whose noise seeds '
             'differ; the same perturbations for every candidate make the objective a '
             'deterministic, rugged function. Stage 1: a scrambled Sobol sample of the bounds '
             f'({context["samples"]} points, one run per experiment), in one parallel batch; '
             f'stage 2: Nelder-Mead from the best point ({context["iterations"]} evaluations '
             f'of {context["perturbations"]} runs per experiment; the whole-sample delay '
             'held at its stage-1 value). '
             f'The reported numbers average {context["final_perturbations"]} runs per '
             'experiment at the fitted values as written (3 significant digits).', '',
             f'Noise of the objective at the fit: {_spread(final)}.', '',
             '## Fitted parameters', '',
             '| parameter | fitted | bounds | why these bounds |', '| --- | --- | --- | --- |']
    for b in setup.bounds:
        lines.append(f'| `{b.name}` | {fit.params[b.name]:g} | [{b.low:g}, {b.high:g}] | '
                     f'{b.reason} |')
    lines += ['', f'Objective: {default.objective:.4f} with every effect off, '
              f'{final.objective:.4f} fitted.', '', "## The paper's numbers", '',
              '| target | paper | effects off | fitted simulation | error |',
              '| --- | --- | --- | --- | --- |']
    for t in setup.targets:
        sim, off = final.values[t.label], default.values[t.label]
        lines.append(f'| {t.label} | {t.paper:g} | {off:.4g} | {sim:.4g} | '
                     f'{_pct(_relative(sim, t.paper))} |')
    lines += ['', *_goals(setup, final), '']
    if held is not None and held_score is not None:
        lines += ['## Held-out check', '',
                  f'Fitted without the alpha 0.5 and 0.7 runs ({held.evaluations} '
                  f'evaluations): ' + ', '.join(f'`{k}` = {v:g}' for k, v in held.params.items())
                  + '. Its prediction of the runs it did not see:', '',
                  '| target | paper | predicted | error |', '| --- | --- | --- | --- |']
        worst = 0.0
        for t in setup.targets:
            if t.experiment in HELD_OUT:
                sim = held_score.values[t.label]
                err = _relative(sim, t.paper)
                worst = err if not abs(err) <= abs(worst) else worst
                lines.append(f'| {t.label} | {t.paper:g} | {sim:.4g} | {_pct(err)} |')
        lines += ['', f'Goal: within {GOAL_HELD_OUT:.0%}: '
                  + ('met' if abs(worst) <= GOAL_HELD_OUT else f'not met (worst {_pct(worst)})')
                  + '.', '']
    return '\n'.join(lines)


def _spread(score: Score) -> str:
    runs = score.per_run_objective
    if len(runs) < 2:
        return 'one run per experiment'
    mean = sum(runs) / len(runs)
    return (f'each perturbation on its own scores {", ".join(f"{r:.4f}" for r in runs)} '
            f'(spread {max(runs) - min(runs):.4f} around {mean:.4f}); their average is the '
            f'objective')


def _goals(setup: Setup, score: Score) -> list[str]:
    table = [t for t in setup.targets if t.metric != 'window_peak_cart_m']
    errors = {t.label: _relative(score.values[t.label], t.paper) for t in table}
    outside = {k: v for k, v in errors.items() if not abs(v) <= GOAL_TABLE}
    ratio = score.values.get('smc alpha 0.3 IAE_theta', math.nan) / score.values.get(
        'smc alpha 0.9 IAE_theta', math.nan)
    lines = ['## Goals', '',
             f'- {len(table) - len(outside)} of {len(table)} table numbers within '
             f'{GOAL_TABLE:.0%} of the paper' + (': met.' if not outside else '; outside: '
                                                + ', '.join(f'{k} ({_pct(v)})'
                                                            for k, v in outside.items()) + '.'),
             f'- IAE_theta(0.3) / IAE_theta(0.9) = {ratio:.2f} (paper {PAPER_ALPHA_RATIO:.2f}, '
             f'goal >= {GOAL_ALPHA_RATIO:g}): ' + ('met.' if ratio >= GOAL_ALPHA_RATIO
                                                    else 'not met.')]
    return lines


def write_configs(directory: Path, base: Config, fit: Fit,
                  outputs: Outputs | None = None) -> list[Path]:
    """rig_like.yaml (what differs from base) and nuts_on_tip.yaml (the tip mass).

    With ``outputs``, written under its temporary names (cip_ros.tools.stopping).
    """
    directory.mkdir(parents=True, exist_ok=True)
    values = differing(base, fit.params)
    rig = directory / 'rig_like.yaml'
    nuts = directory / 'nuts_on_tip.yaml'
    write = outputs.file if outputs is not None else (lambda path: path)
    write(rig).write_text(params_yaml(values, [
        "A rig-like simulation: the plant parameters `calibrate` fitted to the paper's",
        'Tables II-III (docs/rig_like.md). Only what differs from config/cip_ros.yaml; use',
        'it over that file: --params-file config/cip_ros.yaml --params-file '
        'config/rig_like.yaml', 'Generated by `calibrate`; run it again rather than edit.']))
    tip = {'effects.tip_mass_kg': fit.params.get('effects.tip_mass_kg',
                                                 base.effects.tip_mass_kg)}
    write(nuts).write_text(params_yaml(tip, [
        "The nuts on the pendulum tip (the paper's unknown lumped disturbance) as the point",
        "mass `calibrate` fitted; the controller's model does not know it. Use over",
        'config/cip_ros.yaml. Generated by `calibrate`.']))
    return [rig, nuts]


def _output_folders(args: argparse.Namespace) -> tuple[Path, Path]:
    """The report and configuration folders, made (ConfigError if one cannot be).

    Both are written only at the end, after hours of work: made now, once both are known
    to be possible.
    """
    out, target = Path(args.out), _config_target(args)
    folders = ((out, '--out'), (target, '--config-dir'))
    for folder, what in folders:
        check_output_folder(folder, what)
    for folder, what in folders:
        make_output_folder(folder, what)
    return out, target


class Fitted(NamedTuple):
    """Both fits and the scores reported, with how many runs they took and where."""

    fit: Fit
    held: Fit | None
    final: Score
    default: Score
    held_score: Score | None
    runs: int
    workers: str


def fit_all(args: argparse.Namespace, setup: Setup) -> Fitted:
    """The fit, the held-out fit and the final scores, on the command line's Engine."""
    with Engine(args.workers, args.scheduler) as engine:
        progress = ProgressLine('calibrate', args.progress)
        fit, held = calibrate(setup, engine, samples=args.samples,
                              iterations=args.iterations, perturbations=args.perturbations,
                              seed=args.seed, held_out=() if args.no_held_out else HELD_OUT,
                              progress=progress,
                              log=lambda m: print(f'calibrate: {m}', file=sys.stderr))
        fit = replace(fit, params=rounded(fit.params))
        evaluator = Evaluator(setup, engine, progress)
        candidates = [fit.params, {}] + ([rounded(held.params)] if held else [])
        scores = evaluator.many(candidates, args.final_perturbations)
        held_score = scores[2][0] if held else None
        if held is not None:
            held = replace(held, params=rounded(held.params))
        workers = args.scheduler or f'{engine.workers} local processes'
    runs = fit.runs + (held.runs if held else 0) + evaluator.runs + args.samples * len(
        setup.experiments)
    return Fitted(fit, held, scores[0][0], scores[1][0], held_score, runs, workers)


def write_results(out: Path, target: Path, base: Config, setup: Setup, fitted: Fitted,
                  context: Mapping[str, Any]) -> list[Path]:
    """calibration.md and .json into ``out``, the parameters files into ``target``.

    Put in place together (cip_ros.tools.stopping): a stop or an error leaves the old
    files as they were. Returns the parameters files' paths.
    """
    fit, held, final = fitted.fit, fitted.held, fitted.final
    text = report(setup, fit, final, fitted.default, held, fitted.held_score, context)
    try:
        with Outputs(written=f'{out / "calibration.md"} written') as outputs:
            outputs.file(out / 'calibration.md').write_text(text)
            outputs.file(out / 'calibration.json').write_text(json.dumps({
                'params': fit.params, 'objective': final.objective, 'values': final.values,
                'default_values': fitted.default.values,
                'held_out_params': held.params if held else None,
                'held_out_values': fitted.held_score.values if fitted.held_score else None,
                **context}, indent=2, default=str))
            return write_configs(target, base, fit, outputs)
    except OSError as err:
        raise CipError(f'cannot write the results: {err}') from err


def main(argv: list[str] | None = None) -> int:
    """Calibrate; exit 2 on a bad argument or configuration."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format='%(levelname)s %(name)s: %(message)s')
    start, load_before = time.perf_counter(), os.getloadavg()[0]
    try:
        _check(args)
        base = base_config(args.params)
        setup = Setup(base, load_scenarios(),
                      bounds=DEFAULT_BOUNDS + ((ESTIMATOR_BOUND,) if args.fit_estimator else ()))
        if args.duration is not None:
            setup = replace(setup, experiments=tuple(
                replace(e, duration_s=args.duration) for e in setup.experiments))
        folders = (Path(args.out), _config_target(args))
        stopping.leaves(f'nothing written ({" and ".join(map(str, folders))} as they were)')
        with folders_made(*folders):  # folders made for results never written go again
            out, target = _output_folders(args)
            fitted = fit_all(args, setup)
            context = {
                'command': ' '.join(['calibrate', *(argv if argv is not None else sys.argv[1:])]),
                'wall_s': time.perf_counter() - start, 'workers': fitted.workers,
                'runs': fitted.runs, 'load_before': load_before,
                'load_after': os.getloadavg()[0], 'samples': args.samples,
                'iterations': args.iterations, 'perturbations': args.perturbations,
                'final_perturbations': args.final_perturbations,
                'duration_s': max(e.duration_s for e in setup.experiments)}
            paths = write_results(out, target, base, setup, fitted, context)
    except CipError as err:
        print(f'calibrate: error: {err}', file=sys.stderr)
        return 2
    print(f'calibrate: objective {fitted.final.objective:.4f} in {context["wall_s"]:.0f} s; '
          f'wrote {out / "calibration.md"}, ' + ', '.join(str(p) for p in paths))
    return 0


if __name__ == '__main__':
    sys.exit(main())
