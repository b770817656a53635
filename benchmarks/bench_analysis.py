"""Time ``load_run`` + ``analyze_run`` on a 100 s, 1 kHz bag of all 8 loop topics.

Target: at most 2 s per run (the median of 5 is printed). Usage::

    .venv/bin/python benchmarks/bench_analysis.py [--storage mcap|sqlite3] [--repeat 5]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import tempfile
import time

import numpy as np

from cip_ros.analysis.bagdata import load_run
from cip_ros.analysis.report import analyze_run
from cip_ros.analysis.synthetic import LoopSignals, write_loop_bag

TARGET_S = 2.0


def build_bag(path: Path, storage: str, duration_s: float = 100.0,
              rate_hz: float = 1000.0) -> int:
    """A damped-oscillation run with a disturbance step; returns the message count."""
    t = np.arange(int(duration_s * rate_hz)) / rate_hz
    x = 0.036 * np.exp(-0.2 * t) * np.cos(2.0 * t)
    theta = 0.124 * np.exp(-0.5 * t) * np.cos(5.0 * t)
    u = -0.5 * np.exp(-0.3 * t) * np.sin(3.0 * t)
    d = np.where((t >= 30.0) & (t < 50.0), 0.08, 0.0)
    signals = LoopSignals.make(t, x, theta, u, d)
    counts = write_loop_bag(path, signals, storage=storage, fast=True, latency_ramp_ms=0.5,
                            metadata={'controller_type': 'smc', 'alpha': 0.7,
                                      'scenario': 'disturbance', 'mode': 'realtime',
                                      'sample_rate_hz': rate_hz})
    return sum(counts.values())


def main(argv: list[str] | None = None) -> int:
    """Build the bag, time the analysis, print the figures; exit 1 above the target."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    parser.add_argument('--repeat', type=int, default=5)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix='cip_bench_') as tmp:
        bag = Path(tmp) / 'run'
        start = time.perf_counter()
        messages = build_bag(bag, args.storage)
        size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
        print(f'built {bag.name} ({args.storage}): {messages} messages, {size_mb:.1f} MB, '
              f'{time.perf_counter() - start:.1f} s')
        times = []
        for i in range(args.repeat):
            start = time.perf_counter()
            run = load_run(bag)
            loaded = time.perf_counter() - start
            analysis = analyze_run(run)
            wall = time.perf_counter() - start
            times.append(wall)
            print(f'run {i + 1}: {wall:.3f} s (load {loaded:.3f} s via {run.reader}, '
                  f'analyse {wall - loaded:.3f} s); IAE_x {analysis.metrics.iae_x:.4f}')
        median = statistics.median(times)
        verdict = 'ok' if median <= TARGET_S else 'TOO SLOW'
        print(f'median {median:.3f} s (target <= {TARGET_S:.1f} s): {verdict}')
    return 0 if median <= TARGET_S else 1


if __name__ == '__main__':
    sys.exit(main())
