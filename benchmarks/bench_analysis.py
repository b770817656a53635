"""Time ``load_run`` + ``analyze_run`` on 1 kHz bags of all 8 loop topics, 100 s to 1600 s.

For each duration a bag is built once (a damped oscillation with a disturbance step);
each run of the analysis is then a fresh process, which prints its wall time and its
peak resident memory (``VmHWM``, interpreter and imports included; see ``CHILD`` for why
not ``ru_maxrss``). The script prints per duration the median time, the median peak RSS
and the time per second of run, then a straight line fitted to the times (a fixed
start-up cost and a cost per second of run) and the cost per second of run between
consecutive durations.

Targets: the longest run (1600 s) in <= 8 s, a peak RSS <= 500 MB at every duration; the
cost per second of run flat (within 20 %) from the shortest to the longest. With three
durations or more that is the cost between consecutive durations, which a fixed start-up
cost does not bend but any growth faster than linear does; with two, the time per second
of run itself. Usage::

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
from numpy.typing import NDArray

from cip_ros.testing.synthetic import LoopSignals, write_loop_bag

TARGET_LONGEST_S = 8.0
TARGET_RSS_MB = 500.0
TARGET_FLATNESS = 0.20

CHILD = """
import json, sys, time
from cip_ros.analysis import analyze_run, load_run
start, cpu = time.perf_counter(), time.process_time()
run = load_run(sys.argv[1])
analysis = analyze_run(run)
wall, cpu = time.perf_counter() - start, time.process_time() - cpu
with open('/proc/self/status') as status:
    hwm_kb = next(int(line.split()[1]) for line in status if line.startswith('VmHWM:'))
print(json.dumps({'wall_s': wall, 'cpu_s': cpu, 'rss_mb': hwm_kb / 1024.0,
                  'reader': run.reader, 'iae_x': analysis.metrics.iae_x}))
"""
"""One analysis; its peak RSS is VmHWM, the high-water mark of this program's own memory.

Not ``ru_maxrss``: subprocess starts the child with vfork, and at exec Linux records the
high-water mark of the memory the child leaves, which under vfork is the parent's. The
child's ``ru_maxrss`` is therefore at least the parent's peak RSS, here that of building
the longest bag so far (700 MB for the 1600 s one).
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
    rows = sorted(rows)
    durations = np.array([r[0] for r in rows])
    walls, rss, cpus = (np.array([r[i] for r in rows]) for i in (1, 2, 3))
    raw = _spread(walls / durations)
    if len(rows) >= 2 and durations[-1] > durations[0]:
        slope, fixed = np.polyfit(durations, walls, 1)
        cpu_slope, cpu_fixed = np.polyfit(durations, cpus, 1)
        print(f'fitted: {fixed:.3f} s (CPU {cpu_fixed:.3f} s) fixed + {slope * 1e3:.2f} ms '
              f'(CPU {cpu_slope * 1e3:.2f} ms) per s of run')
    print(f'time per s of run, fixed cost included, varies by {raw * 100:.0f} % (CPU '
          f'{_spread(cpus / durations) * 100:.0f} %)')
    if len(rows) >= 3:
        marginal = np.diff(walls) / np.diff(durations)
        cpu_marginal = np.diff(cpus) / np.diff(durations)
        flatness = _spread(marginal)
        spans = ', '.join(f'{m * 1e3:.2f} ms ({a:.0f}-{b:.0f} s)' for m, a, b in
                          zip(marginal, durations[:-1], durations[1:], strict=True))
        print(f'time per s of run between consecutive durations: {spans}; varies by '
              f'{flatness * 100:.0f} % (CPU {_spread(cpu_marginal) * 100:.0f} %; target <= '
              f'{TARGET_FLATNESS * 100:.0f} %)')
    else:
        flatness = raw
    ok = walls[-1] <= TARGET_LONGEST_S and rss.max() <= TARGET_RSS_MB \
        and flatness <= TARGET_FLATNESS
    print(f'longest {walls[-1]:.2f} s (target <= {TARGET_LONGEST_S:.0f} s), peak RSS '
          f'{rss.min():.0f} to {rss.max():.0f} MB (target <= {TARGET_RSS_MB:.0f} MB): '
          f'{"ok" if ok else "MISSED"}')
    return 0 if ok else 1


def _spread(values: NDArray[np.float64]) -> float:
    """Largest over smallest, minus 1; inf if a value is not positive."""
    low = float(values.min())
    return float(values.max()) / low - 1.0 if low > 0.0 else float('inf')


def _size_mb(bag: Path) -> float:
    return sum(p.stat().st_size for p in bag.iterdir()) / 1e6


if __name__ == '__main__':
    sys.exit(main())
