"""Wall time of the offline closed loop on a 100 s scenario (target: at most 1 s per run).

    .venv/bin/python benchmarks/bench_offline.py [--runs 5]

Runs the paper's disturbance scenario (100 s at 1 kHz, 100001 samples) with quantised
encoders and the Kalman estimator, for each controller, and prints every run's wall
time and the median.
"""

from __future__ import annotations

import argparse
import statistics
import time

from cip_ros.core.config import Config
from cip_ros.core.runner import run_closed_loop, with_controller
from cip_ros.core.scenarios import get_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=5)
    args = parser.parse_args()
    scenario = get_scenario('disturbance')
    for controller in ('ilqr', 'smc'):
        config = with_controller(Config(), controller)
        walls = []
        for _ in range(args.runs):
            start = time.perf_counter()
            run = run_closed_loop(config, scenario, sensors='encoders')
            walls.append(time.perf_counter() - start)
        assert run.fell_at_s is None and len(run.time_s) == 100001
        print(f'{controller}: 100 s scenario, runs (s): '
              f'{", ".join(f"{w:.3f}" for w in walls)}; median {statistics.median(walls):.3f} s '
              f'(target <= 1 s)')


if __name__ == '__main__':
    main()
