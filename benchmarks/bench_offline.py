"""Wall time of the offline closed loop on a 100 s scenario (target: at most 0.4 s per run).

    .venv/bin/python benchmarks/bench_offline.py [--runs 5]

Runs the paper's disturbance scenario (100 s at 1 kHz, 100001 samples) with quantised
encoders and the Kalman estimator, for each controller, two ways: ``run_stepwise`` (the
stage objects called one after another, as the loop ran before it was fused) and
``run_closed_loop`` (the fused loop, the same floats). Prints every run's wall time and the
medians of wall and CPU time, then the same for a run with every plant effect on, and the
run-steps per second. On a machine shared with other work the CPU time is the steadier
figure.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
import os
import statistics
import time

from cip_ros.core.config import Config, from_flat
from cip_ros.core.runner import run_closed_loop, run_stepwise, Trajectory
from cip_ros.core.scenarios import get_scenario, Scenario

TARGET_S = 0.4
RIG_LIKE = {'effects.tip_mass_kg': 0.05, 'effects.drive_lag_s': 0.01,
            'effects.actuation_delay_samples': 2, 'effects.pendulum_noise_counts': 0.5}


def _time(run: Callable[[Config, Scenario], Trajectory], config: Config, scenario: Scenario,
          runs: int) -> tuple[list[float], float, int]:
    walls, cpus, samples = [], [], 0
    for _ in range(runs):
        start, cpu = time.perf_counter(), time.process_time()
        out = run(config, scenario)
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
        samples = len(out.time_s)
        assert out.fell_at_s is None
    return walls, statistics.median(cpus), samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=5)
    args = parser.parse_args()
    scenario = get_scenario('disturbance')
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores')
    cases = [(c, from_flat({'controller_type': c}, Config())) for c in ('ilqr', 'smc')]
    cases.append(('smc, rig-like effects', from_flat({**RIG_LIKE, 'controller_type': 'smc'},
                                                      Config())))
    for name, config in cases:
        for label, run in (('stepwise', run_stepwise), ('fused', run_closed_loop)):
            walls, cpu, samples = _time(run, config, scenario, args.runs)
            wall = statistics.median(walls)
            print(f'{name}, {label}: 100 s scenario, runs (s): '
                  f'{", ".join(f"{w:.3f}" for w in walls)}; median {wall:.3f} s wall, '
                  f'{cpu:.3f} s CPU, {samples / wall:,.0f} run-steps/s'
                  + (f' (target <= {TARGET_S} s)' if label == 'fused' else ''))


if __name__ == '__main__':
    main()
