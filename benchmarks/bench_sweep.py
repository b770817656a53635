"""Sweep throughput: runs per second on one core and on every core (target: >= 1.8 x).

    .venv/bin/python benchmarks/bench_sweep.py [--runs 16] [--duration 20] [--repeat 3]

A grid of encoder + Kalman runs (alpha x k_sw, the stabilisation scenario shortened to
``--duration`` s) through the sweep engine with one worker (in this process) and with one
process per core; prints each repeat's wall time, the medians, runs/s, run-steps/s and the
speed-up, and how many cores the runs kept busy (CPU seconds of this process and its pool's
processes over the wall time): on a machine shared with other work the speed-up is bounded
by the cores left, which that figure shows.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import statistics
import time

from cip_ros.core.config import Config
from cip_ros.core.scenarios import get_scenario
from cip_ros.studies.engine import Engine, RunSpec

TARGET = 1.8


def _cpu_s() -> float:
    """CPU time of this process and of its finished-or-running pool processes (s)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    return own.ru_utime + own.ru_stime + sum(_children())


def _children() -> list[float]:
    total = []
    for child in multiprocessing.active_children():
        try:
            with open(f'/proc/{child.pid}/stat') as stream:
                fields = stream.read().rsplit(')', 1)[1].split()
            total.append((int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK'))
        except OSError:
            continue
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=16)
    parser.add_argument('--duration', type=float, default=20.0)
    parser.add_argument('--repeat', type=int, default=3)
    args = parser.parse_args()
    scenario = get_scenario('stabilization')
    specs = [RunSpec(Config(), scenario, (('alpha', 0.3 + 0.6 * i / max(args.runs - 1, 1)),),
                     duration_s=args.duration) for i in range(args.runs)]
    steps = args.runs * (int(round(args.duration * 1000)) + 1)
    cores = os.cpu_count() or 1
    print(f'{args.runs} runs of {args.duration:g} s; load average {os.getloadavg()[0]:.1f} on '
          f'{cores} cores')
    medians = {}
    for workers in (1, cores):
        with Engine(workers) as engine:
            engine.map(specs[:workers])  # start the pool's processes outside the timing
            walls, used = [], []
            for _ in range(args.repeat):
                start, cpu = time.perf_counter(), _cpu_s()
                rows = engine.map(specs)
                walls.append(time.perf_counter() - start)
                used.append((_cpu_s() - cpu) / walls[-1])
                assert all(r['balanced'] == 1.0 for r in rows)
        medians[workers] = statistics.median(walls)
        print(f'{workers} worker(s): {", ".join(f"{w:.2f}" for w in walls)} s; median '
              f'{medians[workers]:.2f} s, {args.runs / medians[workers]:.2f} runs/s, '
              f'{steps / medians[workers]:,.0f} run-steps/s; cores busy with the runs: '
              f'{statistics.median(used):.2f}')
    print(f'speed-up on {cores} cores: {medians[1] / medians[cores]:.2f} x (target >= '
          f'{TARGET} x)')


if __name__ == '__main__':
    main()
