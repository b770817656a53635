"""Time ``load_run`` + ``analyze_run`` on 1 kHz bags of all 8 loop topics, 100 s to 1600 s.

For each duration a bag is built once (a damped oscillation with a disturbance step);
each run of the analysis is then a fresh process, which prints its wall time and its
peak resident memory (``ru_maxrss``, interpreter and imports included). The script
prints per duration the median time, the median peak RSS and the time per second of
run, then the slope between the shortest and the longest run.

Targets: the longest run (1600 s) in <= 8 s with a peak RSS <= 500 MB; time per second
of run flat (within 20 %) from the shortest to the longest. Usage::

    .venv/bin/python benchmarks/bench_analysis.py [--durations 100 400 1600]
        [--repeat 3] [--storage mcap|sqlite3] [--compression none|zstd] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from cip_ros.analysis.synthetic import LoopSignals, write_loop_bag

TARGET_LONGEST_S = 8.0
TARGET_RSS_MB = 500.0
TARGET_FLATNESS = 0.20

CHILD = """
import json, resource, sys, time
from cip_ros.analysis import analyze_run, load_run
start, cpu = time.perf_counter(), time.process_time()
run = load_run(sys.argv[1])
analysis = analyze_run(run)
wall, cpu = time.perf_counter() - start, time.process_time() - cpu
rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
print(json.dumps({'wall_s': wall, 'cpu_s': cpu, 'rss_mb': rss_mb, 'reader': run.reader,
                  'iae_x': analysis.metrics.iae_x}))
"""


def build_bag(path: Path, storage: str, duration_s: float = 100.0, rate_hz: float = 1000.0,
              compression: str = 'none') -> int:
    """A damped-oscillation run with a disturbance step; returns the message count."""
    t = np.arange(int(duration_s * rate_hz)) / rate_hz
    x = 0.036 * np.exp(-0.2 * t) * np.cos(2.0 * t)
    theta = 0.124 * np.exp(-0.5 * t) * np.cos(5.0 * t)
    u = -0.5 * np.exp(-0.3 * t) * np.sin(3.0 * t)
    d = np.where((t >= 30.0) & (t < 50.0), 0.08, 0.0)
    signals = LoopSignals.make(t, x, theta, u, d)
    counts = write_loop_bag(path, signals, storage=storage, fast=True, latency_ramp_ms=0.5,
                            compression=compression,
                            metadata={'controller_type': 'smc', 'alpha': 0.7,
                                      'scenario': 'disturbance', 'mode': 'realtime',
                                      'time_base': 'wall', 'sample_rate_hz': rate_hz})
    return sum(counts.values())


def analyse_once(bag: Path) -> dict[str, float]:
    """One analysis in a fresh process: its wall time and peak RSS."""
    out = subprocess.run([sys.executable, '-c', CHILD, str(bag)], check=True,
                         capture_output=True, text=True).stdout
    result: dict[str, float] = json.loads(out.strip().splitlines()[-1])
    return result


def main(argv: list[str] | None = None) -> int:
    """Build the bags, time the analyses, print the figures; exit 1 when a target is missed."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--durations', type=float, nargs='+', default=[100.0, 400.0, 1600.0])
    parser.add_argument('--repeat', type=int, default=3)
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    parser.add_argument('--compression', choices=('none', 'zstd'), default='none')
    parser.add_argument('--keep', metavar='DIR', help='build the bags here and keep them')
    args = parser.parse_args(argv)
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix='cip_bench_'))
    print(f'load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores')
    rows = []
    try:
        for duration in args.durations:
            bag = root / f'run_{duration:g}s_{args.storage}_{args.compression}'
            if not bag.exists():
                start = time.perf_counter()
                messages = build_bag(bag, args.storage, duration, compression=args.compression)
                print(f'built {bag.name}: {messages} messages, {_size_mb(bag):.0f} MB, '
                      f'{time.perf_counter() - start:.0f} s')
            runs = [analyse_once(bag) for _ in range(args.repeat)]
            wall = statistics.median(r['wall_s'] for r in runs)
            cpu = statistics.median(r['cpu_s'] for r in runs)
            rss = statistics.median(r['rss_mb'] for r in runs)
            rows.append((duration, wall, rss, cpu))
            walls = ', '.join(f'{r["wall_s"]:.2f}' for r in runs)
            print(f'{duration:6.0f} s run, {_size_mb(bag):6.0f} MB: load + analyse '
                  f'{walls} s -> median {wall:.2f} s (CPU {cpu:.2f} s), peak RSS {rss:.0f} MB, '
                  f'{wall / duration * 1e3:.2f} ms (CPU {cpu / duration * 1e3:.2f} ms) per s '
                  f'of run (via {runs[0]["reader"]}); load average {os.getloadavg()[0]:.2f}')
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return _verdict(rows)


def _verdict(rows: list[tuple[float, float, float, float]]) -> int:
    (d0, w0, _, c0), (d1, w1, r1, c1) = rows[0], rows[-1]
    per_s = [w / d for d, w, _, _ in rows]
    cpu_per_s = [c / d for d, _, _, c in rows]
    flatness = max(per_s) / min(per_s) - 1.0
    cpu_flatness = max(cpu_per_s) / min(cpu_per_s) - 1.0
    slope = (w1 - w0) / (d1 - d0) if d1 > d0 else float('nan')
    cpu_slope = (c1 - c0) / (d1 - d0) if d1 > d0 else float('nan')
    ok = w1 <= TARGET_LONGEST_S and r1 <= TARGET_RSS_MB and flatness <= TARGET_FLATNESS
    print(f'slope {slope * 1e3:.2f} ms (CPU {cpu_slope * 1e3:.2f} ms) per s of run between '
          f'{d0:.0f} s and {d1:.0f} s; time per s of run varies by {flatness * 100:.0f} % '
          f'(CPU {cpu_flatness * 100:.0f} %; target <= {TARGET_FLATNESS * 100:.0f} %); '
          f'longest {w1:.2f} s (target <= {TARGET_LONGEST_S:.0f} s), peak RSS {r1:.0f} MB '
          f'(target <= {TARGET_RSS_MB:.0f} MB): {"ok" if ok else "MISSED"}')
    return 0 if ok else 1


def _size_mb(bag: Path) -> float:
    return sum(p.stat().st_size for p in bag.iterdir()) / 1e6


if __name__ == '__main__':
    sys.exit(main())
