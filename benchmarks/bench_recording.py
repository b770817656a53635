"""Recording in real time: how many samples each storage costs the 1 kHz loop.

    .venv/bin/python benchmarks/bench_recording.py [--runs 5] [--seconds 10]

Runs the composed real-time graph with the recorder (``sim_graph --record``, mode
realtime) for ``--seconds``, alternating MCAP and sqlite3 run by run, each on its own
ROS_DOMAIN_ID, and reads every bag back. Per run it prints:

- ``missing``: encoder samples the bag lacks between its first and last one (gaps in the
  sequence of ~1 ms tick stamps), a tick the plant itself missed included;
- ``gaps>5ms``: holes of more than 5 ms in that sequence;
- ``paused_ms``: the plant's own count of time its process was not scheduled (from its
  last /diagnostics report in the bag);
- ``applied``: the share of cycles that ran at a new command (the plant's summary line).

Then the median of each figure per storage.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import re
import statistics
import subprocess
import sys
import tempfile

import numpy as np

from cip_ros.analysis import load_run

BIN = Path(sys.executable).parent
APPLIED = re.compile(r'finished (\d+) samples: (\d+) commands applied')


def _paused_ms(bag: Path) -> float:
    from rosbags.highlevel import AnyReader
    last = float('nan')
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == '/diagnostics']
        for conn, _, raw in reader.messages(connections=connections):
            for status in reader.deserialize(raw, conn.msgtype).status:
                if status.name.startswith('plant_sim'):
                    values = {kv.key: kv.value for kv in status.values}
                    if 'paused_ms' in values:
                        last = float(values['paused_ms'])
    return last


def run(storage: str, seconds: float, domain: int, folder: Path) -> dict[str, float]:
    """One recorded real-time run; its figures."""
    bag = folder / f'{storage}_{domain}'
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    done = subprocess.run(
        [str(BIN / 'sim_graph'), '--record', '--ros-args', '-p', 'mode:=realtime',
         '-p', f'sim.duration_s:={seconds}', '-p', f'recorder.bag_path:={bag}',
         '-p', f'recorder.storage:={storage}', '-p', 'diagnostics_period_s:=0.5'],
        env=env, capture_output=True, text=True, timeout=seconds + 120)
    if done.returncode != 0:
        raise RuntimeError(f'{storage} run failed ({done.returncode}):\n{done.stderr[-2000:]}')
    stamps = load_run(bag).series('encoder/counts').stamp_ns
    assert stamps is not None
    # Real-time stamps are the plant's tick times: about 1 ms apart, with jitter.
    gaps_ns = np.diff(np.unique(stamps))
    missing = np.maximum(np.rint(gaps_ns / 1e6) - 1, 0)
    applied = APPLIED.search(done.stderr)
    return {'missing': float(np.sum(missing)), 'gaps>5ms': float(np.sum(gaps_ns > 5e6)),
            'paused_ms': _paused_ms(bag),
            'applied': int(applied.group(2)) / int(applied.group(1)) if applied else float('nan')}


def main() -> int:
    """Alternate the storages, print every run and the medians."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=5)
    parser.add_argument('--seconds', type=float, default=10.0)
    args = parser.parse_args()
    results: dict[str, list[dict[str, float]]] = {'mcap': [], 'sqlite3': []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for storage in results:
                figures = run(storage, args.seconds, 150 + 2 * i + len(results[storage]) % 2,
                              Path(tmp))
                results[storage].append(figures)
                print(f'{storage:8s} run {i + 1}: ' + ', '.join(
                    f'{k} {v:.4g}' for k, v in figures.items()), flush=True)
    for storage, runs in results.items():
        medians = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        print(f'median {storage:8s} ({len(runs)} runs of {args.seconds:g} s): ' + ', '.join(
            f'{k} {v:.4g}' for k, v in medians.items()))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
