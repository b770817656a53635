"""The rig path in real time: rig_graph against virtual_rig over a pseudo-terminal.

    .venv/bin/python benchmarks/bench_rig.py [--runs 3] [--seconds 10]
        [--handoff task timer] [--priority] [--no-floor]

Each run starts ``virtual_rig --hold --trace`` (the device, its own process) and
``rig_graph`` (the bridge and the four loop nodes composed, its own process), waits for
the hand to let the pendulum go (the first applied COMMAND), and measures a window of
``--seconds`` on the device's own trace, one line per tick:

- ``applied``: the share of the device's ARMED ticks at which a new COMMAND was applied
  (target >= 99.5 %);
- latency, device sample -> command back at the device: ``command_rx_us`` minus the
  ``t_us`` of the STATE the command answers (spec 7.6, device clock; median target
  <= 1 ms, p99 <= 2 ms), nearest rank (``cip_ros.core.stats``);
- CPU cores of the rig_graph process over the window (``/proc``; target <= 0.8), and of
  virtual_rig for reference;
- the ticks the virtual device itself started late (its LATE_TICK), which says how
  loaded the machine was.

``--priority`` (root only) runs virtual_rig at ``chrt -f 20`` (a device is a
microcontroller: its ticks are never late) and rig_graph at ``nice -n -10``, as a rig's
host runs its loop; without it both share the machine with its other work on equal terms.

The floor is ``benchmarks/bench_pty.py``'s echo device for the same length: STATE sent
-> COMMAND received over the pty alone, answered in SerialLink's reader thread. Each
``--handoff`` (``rig.handoff``: task or timer) is run ``--runs`` times; the medians are
printed last, with the load average before and after.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

from bench_graph import proc_cpu_s
from bench_pty import run_echo

from cip_ros.core.stats import percentile
from cip_ros.device.protocol import DeviceMode, Status
from cip_ros.device.trace import TraceFollower, TraceRow

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / 'config' / 'cip_ros.yaml')
START_LIMIT_S = 120.0


def figures(rows: list[TraceRow]) -> dict[str, float]:
    """Applied share and latency (ms) over trace rows, from the device's own columns."""
    armed = [r for r in rows if r.mode == DeviceMode.ARMED]
    applied = [r for r in armed if r.status & Status.COMMAND_APPLIED]
    latencies = [r.command_rx_us - r.command_state_t_us for r in applied
                 if r.command_state_t_us]
    return {'ticks': len(rows), 'armed': len(armed),
            'applied': len(applied) / len(armed) if armed else 0.0,
            'median_ms': percentile(latencies, 50) / 1e3,
            'p99_ms': percentile(latencies, 99) / 1e3,
            'max_ms': max(latencies) / 1e3 if latencies else float('nan'),
            'late_ticks': sum(1 for r in rows if r.status & Status.LATE_TICK) /
            max(1, len(rows)),
            'fell': float(any(abs(r.theta_rad) > 0.5 for r in rows))}


def run(seconds: float, handoff: str, domain: int, logdir: Path,
        priority: bool) -> dict[str, float]:
    """Long because it starts two processes, waits, measures and stops them, in order."""
    trace = logdir / f'trace_{handoff}_{domain}.csv'
    device = ['chrt', '-f', '20'] if priority else []
    host = ['nice', '-n', '-10'] if priority else []
    rig = subprocess.Popen([*device, sys.executable, '-m', 'cip_ros.tools.virtual_rig',
                            '--hold', '--trace', str(trace)], stdout=subprocess.PIPE, text=True)
    assert rig.stdout is not None
    port = rig.stdout.readline().strip()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    log = (logdir / f'rig_graph_{handoff}_{domain}.log').open('wb')
    graph = subprocess.Popen([*host, sys.executable, '-m', 'cip_ros.nodes.rig_graph',
                              '--ros-args',
                              '--params-file', PARAMS, '-p', f'rig.port:={port}',
                              '-p', f'rig.handoff:={handoff}'],
                             env=env, stdout=log, stderr=subprocess.STDOUT)
    reader = TraceFollower(trace)
    try:
        rows: list[TraceRow] = []
        deadline = time.monotonic() + START_LIMIT_S
        while not any(r.status & Status.COMMAND_APPLIED for r in rows):
            if time.monotonic() > deadline or graph.poll() is not None:
                raise SystemExit(f'rig_graph did not start commanding (see {log.name})')
            time.sleep(0.2)
            rows = reader.new_rows()
        time.sleep(0.5)  # past the catch of the initial tilt
        reader.new_rows()
        cpu0, rig_cpu0, t0 = proc_cpu_s([graph.pid]), proc_cpu_s([rig.pid]), time.monotonic()
        time.sleep(seconds)
        cpu1, rig_cpu1, t1 = proc_cpu_s([graph.pid]), proc_cpu_s([rig.pid]), time.monotonic()
        window = reader.new_rows()
    finally:
        for proc in (graph, rig):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in (graph, rig):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()
    out = figures(window)
    out['cores'] = (cpu1 - cpu0) / (t1 - t0)
    out['rig_cores'] = (rig_cpu1 - rig_cpu0) / (t1 - t0)
    return out


def _line(name: str, r: dict[str, Any]) -> str:
    return (f'{name}: applied {100 * r["applied"]:.2f} % of {r["armed"]:.0f} armed ticks; '
            f'sample -> command at the device median {r["median_ms"]:.3f} p99 '
            f'{r["p99_ms"]:.3f} max {r["max_ms"]:.2f} ms; rig_graph {r["cores"]:.2f} cores '
            f'(virtual_rig {r["rig_cores"]:.2f}); device late ticks '
            f'{100 * r["late_ticks"]:.1f} %{"; THE PENDULUM FELL" if r["fell"] else ""}')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=3)
    parser.add_argument('--seconds', type=float, default=10.0)
    parser.add_argument('--handoff', nargs='+', default=['task', 'timer'],
                        choices=['task', 'timer'])
    parser.add_argument('--priority', action='store_true',
                        help='virtual_rig at chrt -f 20, rig_graph at nice -n -10 (root)')
    parser.add_argument('--no-floor', action='store_true', help='skip the pty floor')
    args = parser.parse_args()
    print(f'load average before: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores; '
          f'priority {"raised" if args.priority else "normal"}')
    results: dict[str, list[dict[str, float]]] = {h: [] for h in args.handoff}
    floors = []
    domain = 150 + os.getpid() % 50
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            for handoff in args.handoff:
                domain += 1
                r = run(args.seconds, handoff, domain, Path(tmp), args.priority)
                results[handoff].append(r)
                print(f'  run {k + 1}, ' + _line(f'handoff {handoff}', r), flush=True)
            if not args.no_floor:
                f = run_echo(args.seconds, 'callback')
                floors.append(f)
                print(f'  run {k + 1}, floor (bench_pty echo, answered in the reader '
                      f'thread): median {f["median_us"] / 1e3:.3f} p99 '
                      f'{f["p99_us"] / 1e3:.3f} ms, {f["replies"]} of {f["states"]} answered, '
                      f'{f["late"]} after 1 ms', flush=True)
    print(f'medians of {args.runs} runs x {args.seconds:g} s (over the runs that balanced '
          f'through the window; a fall ends the command stream):')
    for handoff, runs in results.items():
        balanced = [r for r in runs if not r['fell']]
        median = {k: statistics.median(r[k] for r in balanced or runs) for k in runs[0]}
        print(f'  {len(balanced)} of {len(runs)} balanced; ' +
              _line(f'handoff {handoff}', median))
    if floors:
        print(f'  floor: median {statistics.median(f["median_us"] for f in floors) / 1e3:.3f} '
              f'p99 {statistics.median(f["p99_us"] for f in floors) / 1e3:.3f} ms')
    print(f'load average after: {os.getloadavg()[0]:.2f} (1 min)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
