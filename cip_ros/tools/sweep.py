"""``sweep``: the offline closed loop over a grid or a Monte Carlo sample of parameters.

Examples
--------
    sweep --grid alpha=0.3:0.9:4 --grid k_sw=0.5,1,2 --duration 20 --out reports/sweep
    sweep --sample effects.tip_mass_kg=uniform:0:0.3 --sample plant.inertia_kg_m2=\
uniform:0.005:0.01 --samples 200 --controller ilqr --out reports/mismatch
    sweep --grid alpha=0.3,0.7 --scheduler tcp://10.0.0.5:8786

Writes ``sweep.csv`` (one row per run: its parameters, then the indices: IAE and IAC on the
encoder readings, as a rig computes them, the same on the true state, the peak |x|, whether
it balanced) and figures (heat maps over two grid axes, lines over one, the share of runs
that balance over the first sampled parameter). Locally it uses every core; with
``--scheduler`` the same runs go to a Dask distributed cluster, whose workers need cip_ros
installed. Every run's parameters are checked before the first run starts: one invalid
value (``--grid alpha=1.5``) stops the sweep with its reason. Exit codes: 0 done (runs that
fell included), 1 some runs failed (the first one's reason is printed, every one's is in
the table's error column), 2 bad arguments, configuration or output folder, 130 or 143
stopped by SIGINT or SIGTERM (within a second; nothing written, the folder as it was).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import csv
import json
import logging
import math
from pathlib import Path
import sys
import time
from typing import Any

from cip_ros.core.config import Config, load_config
from cip_ros.core.errors import CipError, ConfigError
from cip_ros.core.paths import make_output_folder
from cip_ros.core.runner import SENSOR_MODES
from cip_ros.core.scenarios import config_dir, load_scenarios
from cip_ros.studies.engine import check_spec, Engine, ProgressLine, Row, rows_table, RunSpec
from cip_ros.studies.figures import sweep_figures
from cip_ros.studies.grid import expand, parse_axis, parse_sampled
from cip_ros.tools import stopping
from cip_ros.tools.arguments import (
    duration,
    MAX_OFFLINE_DURATION_S,
    period,
    seed,
    whole,
    workers,
)
from cip_ros.tools.stopping import folders_made, Outputs

MAX_RUNS = 1_000_000
"""Most runs one sweep takes (a typo in a count should not start years of work)."""


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``sweep``."""
    parser = argparse.ArgumentParser(prog='sweep', description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog='\n'.join(__doc__.splitlines()[2:]))
    parser.add_argument('scenario', nargs='?', default='stabilization',
                        help='scenario of scenarios.yaml (default: stabilization)')
    parser.add_argument('--grid', action='append', default=[], metavar='NAME=VALUES',
                        help='grid axis: v1,v2,... or start:stop:count (repeatable)')
    parser.add_argument('--sample', action='append', default=[], metavar='NAME=DIST:A:B',
                        help='Monte Carlo parameter: uniform, loguniform, normal or integers '
                             '(repeatable)')
    parser.add_argument('--samples', type=whole(0, MAX_RUNS), default=0,
                        help='draws per grid point of the --sample parameters')
    parser.add_argument('--seed', type=seed, default=0, help='seed of the draws (default 0)')
    parser.add_argument('--controller', choices=('ilqr', 'smc'),
                        help='controller_type for every run (default: the parameters file)')
    parser.add_argument('--sensors', choices=SENSOR_MODES, default='encoders')
    parser.add_argument('--params', action='append', default=[], metavar='FILE',
                        help='ROS parameters file over config/cip_ros.yaml (repeatable, in '
                             'order, like --params-file)')
    parser.add_argument('--scenarios', help='scenarios file (default: config/scenarios.yaml)')
    parser.add_argument('--duration', type=duration(MAX_OFFLINE_DURATION_S),
                        help='run length (s; default: the scenario)')
    parser.add_argument('--window', metavar='START:END',
                        help='also report the peak |x| within this window (s)')
    parser.add_argument('--out', default='reports/sweep', help='output folder')
    parser.add_argument('--workers', type=workers, help='local processes (default: every core)')
    parser.add_argument('--scheduler', metavar='ADDRESS',
                        help='run on the Dask distributed scheduler at ADDRESS')
    parser.add_argument('--progress', type=period, default=5.0,
                        help='seconds between progress lines (default 5)')
    parser.add_argument('--no-figures', action='store_true', help='write the table only')
    return parser


def base_config(params: Sequence[str]) -> Config:
    """config/cip_ros.yaml with the given parameters files over it, in order."""
    config = load_config(config_dir() / 'cip_ros.yaml')
    for path in params:
        config = load_config(path, config)
    return config


def _window(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        start, end = (float(v) for v in text.split(':'))
    except ValueError as err:
        raise ConfigError(f'--window {text!r} must be START:END in seconds') from err
    if not (math.isfinite(start) and math.isfinite(end) and 0.0 <= start < end):
        raise ConfigError(f'--window {text!r}: need 0 <= START < END')
    return start, end


def build_specs(args: argparse.Namespace) -> tuple[list[RunSpec], Any, Any]:
    """The runs of the command line, and its grid axes and sampled parameters."""
    base = base_config(args.params)
    scenarios = load_scenarios(args.scenarios)
    if args.scenario not in scenarios:
        raise ConfigError(f'scenario {args.scenario!r} is not defined; known: '
                          f'{", ".join(scenarios)}')
    axes = [parse_axis(item) for item in args.grid]
    sampled = [parse_sampled(item) for item in args.sample]
    points = expand(axes, sampled, args.samples, args.seed)
    if len(points) > MAX_RUNS:
        raise ConfigError(f'the sweep has {len(points)} runs; at most {MAX_RUNS} are taken')
    fixed = (('controller_type', args.controller),) if args.controller else ()
    window = _window(args.window)
    specs = [RunSpec(base, scenarios[args.scenario], fixed + point, args.sensors,
                     args.duration, window) for point in points]
    check_specs(specs)
    return specs, axes, sampled


def _point(spec: RunSpec) -> str:
    """`` (alpha=0.5, k_sw=2)``: the run's parameters, or '' for a run of the defaults."""
    return f' ({", ".join(f"{k}={v!r}" for k, v in spec.overrides)})' if spec.overrides else ''


def check_specs(specs: Sequence[RunSpec]) -> None:
    """Raise ConfigError, naming the first invalid run and how many are, if any run is.

    Every run is checked before any starts: a value out of range would otherwise fail its
    run only, and the sweep would end as if it had done its work.
    """
    first: tuple[int, RunSpec, ConfigError] | None = None
    invalid = 0
    for index, spec in enumerate(specs, start=1):
        try:
            check_spec(spec)
        except ConfigError as err:
            invalid += 1
            if first is None:
                first = index, spec, err
    if first is not None:
        index, spec, reason = first
        if len(specs) == 1:
            raise ConfigError(f'{reason} in the only run{_point(spec)}; it was not started') \
                from reason
        raise ConfigError(f'{reason} in run {index} of {len(specs)}{_point(spec)}; {invalid} '
                          f'of the {len(specs)} runs have invalid parameters, none was started') \
            from reason


def write_table(rows: Sequence[Row], path: Path) -> None:
    """The rows as CSV, parameters first (every row has every column)."""
    names = rows_table(rows)
    with path.open('w', newline='') as stream:
        writer = csv.DictWriter(stream, fieldnames=names, restval='')
        writer.writeheader()
        for row in rows:
            writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})


def run_specs(specs: Sequence[RunSpec], args: argparse.Namespace,
              out: Path) -> tuple[list[Row], float]:
    """The rows of the runs, and their wall time (s); a stop says how many were done."""
    progress = ProgressLine('sweep', args.progress)
    done = 0

    def counted(runs: int, total: int) -> None:
        nonlocal done
        done = runs
        progress(runs, total)
    stopping.leaves(lambda: f'{done} of {len(specs)} runs done, no results written '
                            f'({out} left as it was)')
    start = time.perf_counter()
    with Engine(args.workers, args.scheduler) as engine:
        where = args.scheduler or f'{engine.workers} local process(es)'
        print(f'sweep: {len(specs)} runs on {where}', file=sys.stderr)
        rows = engine.map(specs, counted)
    return rows, time.perf_counter() - start


def write_results(rows: Sequence[Row], axes: Any, sampled: Any, out: Path,
                  args: argparse.Namespace, summary: dict[str, Any]) -> list[Path]:
    """sweep.csv, the figures and sweep.json (``summary`` and the figures) in ``out``.

    Written under temporary names and put in place together (cip_ros.tools.stopping): a
    stop or an error leaves ``out`` as it was. Returns the figures' paths.
    """
    try:
        with Outputs(written=f'{out / "sweep.csv"} written') as outputs:
            write_table(rows, outputs.file(out / 'sweep.csv'))
            figures = [] if args.no_figures else \
                sweep_figures(rows, axes, sampled, outputs.folder(out))
            outputs.file(out / 'sweep.json').write_text(json.dumps(
                {**summary, 'figures': [p.name for p in figures]}, indent=2))
    except OSError as err:
        raise CipError(f'cannot write the results in {out}: {err.strerror or err}') from err
    return [out / p.name for p in figures]


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; exit 2 on a bad argument or configuration."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format='%(levelname)s %(name)s: %(message)s')
    out = Path(args.out)
    try:
        specs, axes, sampled = build_specs(args)
        with folders_made(out):  # a folder made for results never written goes again
            make_output_folder(out, '--out')
            rows, wall = run_specs(specs, args, out)
            failed = [(k, r) for k, r in enumerate(rows, start=1) if r['error']]
            fell = sum(1 for r in rows if not r['error'] and r['balanced'] == 0.0)
            figures = write_results(rows, axes, sampled, out, args, {
                'command': ['sweep', *(argv if argv is not None else sys.argv[1:])],
                'runs': len(rows), 'failed': len(failed), 'fell': fell, 'wall_time_s': wall})
    except CipError as err:
        print(f'sweep: error: {err}', file=sys.stderr)
        return 2
    print(f'sweep: {len(rows)} runs in {wall:.1f} s ({fell} fell, {len(failed)} failed): '
          f'{out / "sweep.csv"}' + ''.join(f', {p.name}' for p in figures))
    if failed:
        index, row = failed[0]
        print(f'sweep: {len(failed)} of {len(rows)} runs failed; the first, run {index}'
              f'{_point(specs[index - 1])}: {row["error"]}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
