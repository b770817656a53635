"""CPU cost and size of recording: BagWriter with and without zstd chunk compression.

A recorded run as the recorder sees it: the 8 loop topics at 1 kHz (the messages of a
damped oscillation, serialised as the graph serialises them) and ``/diagnostics`` (six
nodes reporting once a second). Messages are written as fast as the writer takes them;
the log times advance 1 ms per sample, so chunks close every ``flush_period_s`` of log
time as in a live recording. Reported per variant: CPU seconds per second of recorded
run (the process's user + system time; the median of ``--repeat`` runs), the share of
one core that is at 1 kHz, and the bytes per second of run (and per hour). Usage::

    .venv/bin/python benchmarks/bench_bag_writer.py [--seconds 60] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

from cip_ros.bags.writer import BagWriter, ros_typestore
from cip_ros.graph.topics import DIAGNOSTIC_ARRAY, LOOP_TOPICS
from cip_ros.testing.synthetic import (
    loop_topic_values,
    LoopSignals,
    serialize_topic,
    TopicValues,
)

RATE_HZ = 1000.0
VARIANTS = (('mcap', 'none'), ('mcap', 'zstd'), ('sqlite3', 'none'))
BLOCK = 5000


def diagnostics_cdr(stamp_ns: int, count: int) -> list[bytes]:
    """One DiagnosticArray per node, as the nodes publish it (a dozen key/values each)."""
    store = ros_typestore()
    types = store.types
    stamp = types['builtin_interfaces/msg/Time'](sec=stamp_ns // 10**9,
                                                 nanosec=stamp_ns % 10**9)
    out = []
    for node in range(count):
        values = [types['diagnostic_msgs/msg/KeyValue'](key=f'key_{k}', value=f'{k * 1.25:.5f}')
                  for k in range(12)]
        status = types['diagnostic_msgs/msg/DiagnosticStatus'](
            level=0, name=f'/cip/node_{node}', message='ok', hardware_id='',
            values=values)
        msg = types[DIAGNOSTIC_ARRAY](header=types['std_msgs/msg/Header'](stamp=stamp,
                                                                         frame_id=''),
                                      status=[status])
        out.append(bytes(store.serialize_cdr(msg, DIAGNOSTIC_ARRAY)))
    return out


def record(path: Path, storage: str, compression: str, seconds: float) -> tuple[float, int]:
    """Write ``seconds`` of run; returns (CPU seconds spent writing, bytes on disk)."""
    n = int(seconds * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    signals = LoopSignals.make(t, 0.036 * np.exp(-0.02 * t) * np.cos(2.0 * t),
                               0.124 * np.exp(-0.05 * t) * np.cos(5.0 * t),
                               -0.5 * np.exp(-0.03 * t) * np.sin(3.0 * t),
                               np.where((t >= 30.0) & (t < 50.0), 0.08, 0.0))
    values = loop_topic_values(signals)
    stamps = np.rint(t * 1e9).astype(np.int64) + 1_700_000_000_000_000_000
    topics = [f'/cip/{topic.name}' for topic in LOOP_TOPICS]
    diagnostics = diagnostics_cdr(int(stamps[0]), 6)
    cpu = 0.0
    with BagWriter(path, storage=storage, compression=compression) as bag:
        for name, topic in zip(topics, LOOP_TOPICS, strict=True):
            bag.add_topic(name, topic.msgtype, 'reliable')
        bag.add_topic('/diagnostics', DIAGNOSTIC_ARRAY, 'reliable')
        for lo in range(0, n, BLOCK):
            hi = min(n, lo + BLOCK)
            window = {name: serialize_topic(_slice(values[topic.name], lo, hi),
                                            stamps[lo:hi], fast=True)
                      for name, topic in zip(topics, LOOP_TOPICS, strict=True)}
            start = time.process_time()
            for k in range(lo, hi):
                log = int(stamps[k])
                for name in topics:
                    bag.write(name, log + 300_000, window[name][k - lo])
                if k % 1000 == 0:
                    for data in diagnostics:
                        bag.write('/diagnostics', log + 500_000, data)
            cpu += time.process_time() - start
        start = time.process_time()  # the close: last chunk, summary, metadata
    cpu += time.process_time() - start
    return cpu, sum(p.stat().st_size for p in path.iterdir())


def _slice(values: TopicValues, lo: int, hi: int) -> TopicValues:
    return TopicValues(values.msgtype, values.names,
                       {k: v[lo:hi] for k, v in values.fields.items()})


def main(argv: list[str] | None = None) -> int:
    """Record every variant ``--repeat`` times and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--repeat', type=int, default=3)
    args = parser.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix='cip_bench_writer_'))
    print(f'load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; '
          f'{args.seconds:g} s of run, 8 topics at {RATE_HZ:g} Hz + /diagnostics')
    baseline = None
    try:
        for storage, compression in VARIANTS:
            cpus, size = [], 0
            for i in range(args.repeat):
                path = root / f'{storage}_{compression}_{i}'
                cpu, size = record(path, storage, compression, args.seconds)
                cpus.append(cpu / args.seconds)
                shutil.rmtree(path)
            cpu_per_s = statistics.median(cpus)
            rate = size / args.seconds
            baseline = rate if baseline is None else baseline
            print(f'{storage:7s} {compression:4s}: CPU {", ".join(f"{c:.4f}" for c in cpus)} '
                  f's per s of run -> median {cpu_per_s:.4f} ({cpu_per_s * 100:.1f} % of a '
                  f'core); {rate / 1e6:.3f} MB per s of run ({rate * 3600 / 1e9:.2f} GB an '
                  f'hour, {rate / baseline:.2f} of mcap uncompressed); load average '
                  f'{os.getloadavg()[0]:.2f}')
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
