"""``simulate``: the offline closed loop for a named scenario, metrics beside the paper's.

Examples
--------
    simulate stabilization --controller smc --sensors ideal
    simulate disturbance --controller ilqr --json
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from typing import Any

from cip_ros.core.config import Config, load_config
from cip_ros.core.errors import CipError
from cip_ros.core.paper import paper_row
from cip_ros.core.runner import run_closed_loop, SENSOR_MODES, with_controller
from cip_ros.core.scenarios import config_dir, load_scenarios
from cip_ros.tools import stopping
from cip_ros.tools.arguments import duration, MAX_OFFLINE_DURATION_S, parameter


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``simulate``."""
    parser = argparse.ArgumentParser(prog='simulate', description=__doc__.splitlines()[0])
    parser.add_argument('scenario', nargs='?', default='stabilization',
                        help='scenario name from scenarios.yaml (default: stabilization)')
    parser.add_argument('--controller', choices=('ilqr', 'smc', 'both'), default='both',
                        help='controller to run (default: both)')
    parser.add_argument('--alpha', type=parameter('alpha'),
                        help='reaching-law power, 0 < alpha < 1')
    parser.add_argument('--sensors', choices=SENSOR_MODES, default='encoders',
                        help='quantised encoders + estimator, or the ideal true state')
    parser.add_argument('--config', help='ROS parameters file (default: config/cip_ros.yaml)')
    parser.add_argument('--scenarios', help='scenarios file (default: config/scenarios.yaml)')
    parser.add_argument('--duration', type=duration(MAX_OFFLINE_DURATION_S),
                        help=f'override the scenario length (s, at most '
                             f'{MAX_OFFLINE_DURATION_S:g})')
    parser.add_argument('--json', action='store_true', help='print the metrics as JSON')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run and print; exit 2 on a configuration error."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    stopping.leaves('no results printed')
    try:
        base = load_config(args.config or config_dir() / 'cip_ros.yaml')
        scenarios = load_scenarios(args.scenarios)
        if args.scenario not in scenarios:
            raise CipError(f'scenario {args.scenario!r} is not defined; known: '
                           f'{", ".join(scenarios)}')
        scenario = scenarios[args.scenario]
        controllers = ('ilqr', 'smc') if args.controller == 'both' else (args.controller,)
        results: list[dict[str, Any]] = []
        for name in controllers:
            config: Config = with_controller(base, name, args.alpha)
            start = time.perf_counter()
            run = run_closed_loop(config, scenario, sensors=args.sensors,
                                  duration_s=args.duration)
            wall = time.perf_counter() - start
            results.append({
                'scenario': scenario.name, 'controller': name, 'sensors': args.sensors,
                'alpha': config.controller.alpha, 'duration_s': float(run.time_s[-1]),
                'wall_time_s': wall, 'fell_at_s': run.fell_at_s,
                'accel_limited_samples': int(run.accel_limited.sum()),
                'rate_limited_samples': int(run.rate_limited.sum()),
                **run.metrics().as_dict(),
                'paper': paper_row(name, config.controller.alpha, scenario.name),
            })
    except CipError as err:
        print(f'simulate: error: {err}', file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(results, indent=2, default=lambda v: None))
        return 0
    _print_table(results)
    return 0 if all(r['fell_at_s'] is None for r in results) else 1


def _fmt(value: float | None, digits: int = 4) -> str:
    if value is None:
        return '-'
    if math.isinf(value):
        return 'not settled'
    return f'{value:.{digits}f}'


def _print_table(results: list[dict[str, Any]]) -> None:
    print(f'scenario {results[0]["scenario"]}, sensors {results[0]["sensors"]}')
    header = ('controller', 'alpha', 'IAE_x (m s)', 'paper', 'IAE_theta (rad s)', 'paper',
              'IAC (m/s)', 'paper', 'peak |x| (m)', 'settle x (s)', 'wall (s)')
    print(' | '.join(header))
    for r in results:
        paper = r['paper'] or {}
        cells = (r['controller'], f'{r["alpha"]:.2f}' if r['controller'] == 'smc' else '-',
                 _fmt(r['iae_x']), _fmt(paper.get('iae_x')),
                 _fmt(r['iae_theta']), _fmt(paper.get('iae_theta')),
                 _fmt(r['iac']), _fmt(paper.get('iac')),
                 _fmt(r['peak_cart_m'], 3), _fmt(r['settling_time_x_s'], 2),
                 _fmt(r['wall_time_s'], 2))
        print(' | '.join(cells))
        if r['fell_at_s'] is not None:
            print(f'  the pendulum fell at t = {r["fell_at_s"]:.3f} s')


if __name__ == '__main__':
    sys.exit(main())
