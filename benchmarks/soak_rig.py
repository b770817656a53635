"""A soak of the rig path: rig_graph recording against virtual_rig, under the standard load.

    .venv/bin/python benchmarks/soak_rig.py [--minutes 30] [--keep DIR] [--priority 50]

A script, not a test. The standard load (cip_ros.testing.load) runs from 1 s before the
graph to its end. ``virtual_rig --hold --trace`` runs at ``chrt -f 70`` (a device is a
microcontroller: above any host; its trace on /dev/shm), and ``rig_graph --record`` with
``-p realtime.priority:=P`` (``--priority``) records a bag. The soak lasts ``--minutes``
of the device's ticks from 0.5 s after the first applied COMMAND (bench_load's window).
While it runs:

- every 10 s, the resident memory (VmRSS, /proc/<pid>/status) of rig_graph and
  virtual_rig;
- every 2 s, the device trace's new rows, counted and dropped (bench_load.TraceStats):
  the share of ARMED ticks that applied a new COMMAND, gaps of >= 5 and >= 20 ARMED
  ticks without one, the device's command timeouts (its COMMAND_TIMEOUT fault rising),
  the largest |theta|, and the controller's trips (``tripped:`` in rig_graph's log);
- a progress line every minute.

At the end (rig_graph stopped by SIGINT first, so that the recorder closes the bag), with
the targets that set the exit code (0 when all hold, 1 otherwise):

- balanced throughout: no trip, |theta| <= 0.5 rad, the soak ran to its end;
- no device timeout; applied >= 99.5 %;
- the RSS of each process at 1 min and at the end, the growth between them (<= 1 MB) and
  its rate (KB/min);
- the bag complete: metadata.yaml written, ``cip_ros.analysis.load_run`` reads it, and its
  duration at least the soak's wall time (first applied COMMAND to SIGINT, or to the end
  of a process that ended by itself) less 1 s.

``--keep DIR`` keeps the bag, the logs and the trace in DIR (else a temporary folder).
"""

from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Any

from bench_load import (
    before,
    DEVICE_PRIORITY,
    DOMAINS,
    FALL_RAD,
    LogEvents,
    LogFollower,
    rig_host_command,
    ros_env,
    RunFailedError,
    scheduling,
    start_device,
    START_LIMIT_S,
    stop,
    TARGETS,
    trace_folder,
    TraceStats,
)

from cip_ros.analysis import load_run
from cip_ros.bags.metadata import read_bag_info
from cip_ros.device.trace import TraceFollower
from cip_ros.graph.topics import ENCODER_COUNTS
from cip_ros.ros.domains import reserve_domain
from cip_ros.sim.cycles import GAP_COUNTS
from cip_ros.testing.load import StandardLoad

RSS_PERIOD_S = 10.0
TRACE_PERIOD_S = 2.0
PROGRESS_PERIOD_S = 60.0
RSS_REFERENCE_S = 60.0
"""RSS growth is measured from the first sample at or after this time (s)."""
RSS_GROWTH_LIMIT_KB = 1024
BAG_SLACK_S = 1.0


def rss_kb(pid: int) -> int:
    """VmRSS of process ``pid`` (kB); RunFailedError once it has ended."""
    try:
        text = Path(f'/proc/{pid}/status').read_text()
    except FileNotFoundError:
        text = ''
    for line in text.splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1])
    raise RunFailedError(f'process {pid} has ended (no VmRSS in /proc/{pid}/status)')


def memory_report(samples: list[tuple[float, dict[str, int]]]) -> tuple[list[str], bool]:
    """Lines on each process's RSS at 1 min and at the end; whether every growth is in limit."""
    if len(samples) < 2:
        return ['RSS: fewer than two samples'], False
    reference = next((s for s in samples if s[0] >= RSS_REFERENCE_S), samples[0])
    end = samples[-1]
    lines, good = [], True
    note = '' if reference[0] >= RSS_REFERENCE_S else ' (the soak is shorter than that: ' \
        'the first sample)'
    minutes = (end[0] - reference[0]) / 60.0
    for name in end[1]:
        growth = end[1][name] - reference[1][name]
        ok = growth <= RSS_GROWTH_LIMIT_KB
        good = good and ok and minutes > 0
        rate = growth / minutes if minutes > 0 else float('nan')
        lines.append(f'RSS {name}: {reference[1][name] / 1024:.1f} MB at '
                     f'{reference[0] / 60:.1f} min{note}, {end[1][name] / 1024:.1f} MB at '
                     f'{end[0] / 60:.1f} min: growth {growth:+d} kB ({rate:+.1f} KB/min; '
                     f'target <= {RSS_GROWTH_LIMIT_KB // 1024} MB) {"ok" if ok else "MISSED"}')
    return lines, good


def bag_report(bag: Path, wall_s: float) -> tuple[str, bool]:
    """Whether the bag is complete, and its duration and loop samples vs the wall time."""
    if not (bag / 'metadata.yaml').is_file():
        found = ', '.join(sorted(p.name for p in bag.iterdir())) if bag.is_dir() else ''
        return (f'bag {bag}: INCOMPLETE, no metadata.yaml (holds {found or "nothing"}; '
                f'`repair {bag}` may recover it)'), False
    try:
        run = load_run(bag)
        info = read_bag_info(bag)
    except Exception as err:  # whatever the reader says, the bag is not readable
        return f'bag {bag}: UNREADABLE by load_run: {type(err).__name__}: {err}', False
    duration = int(info.get('duration', {}).get('nanoseconds', 0)) * 1e-9
    counts = next((t.count for name, t in run.catalogue.items()
                   if name.endswith(ENCODER_COUNTS.name)), 0)
    ok = duration >= wall_s - BAG_SLACK_S
    rate = counts / duration if duration > 0 else float('nan')
    return (f'bag {bag}: metadata.yaml written, load_run reads it ({run.storage}, '
            f'{len(run.catalogue)} topics); duration {duration:.1f} s vs {wall_s:.1f} s of '
            f'wall time (first applied COMMAND to SIGINT; target >= wall - {BAG_SLACK_S:g} s) '
            f'{"ok" if ok else "MISSED"}; {counts} encoder samples ({rate:.1f} per s)'), ok


def soak(minutes: float, priority: int, folder: Path, keep: bool) -> int:
    """Long because it runs the soak in order: start, follow, stop, report."""
    trace = trace_folder() / f'cip_soak_rig_{os.getpid()}.csv'
    bag = folder / 'bag'
    if bag.exists():
        raise SystemExit(f'{bag} exists: give --keep an empty folder')
    domain = reserve_domain(*DOMAINS, os.getpid() % DOMAINS[1])
    host_log = folder / 'rig_graph.log'
    stats = TraceStats(int(round(minutes * 60_000)))
    logs, events = LogFollower(host_log), LogEvents()
    samples: list[tuple[float, dict[str, int]]] = []
    procs: list[subprocess.Popen[Any]] = []
    failure: str | None = None
    t0 = t_sigint = time.monotonic()
    end_wall = time.time()
    device_scheduling = ''
    killed: list[str] = []
    ended: list[float] = []
    """When a process was seen to have ended by itself."""
    print(f'load average before: {" ".join(f"{v:.2f}" for v in os.getloadavg())} (1, 5, 15 '
          f'min), {os.cpu_count()} cores; soak of {minutes:g} min on ROS_DOMAIN_ID {domain}, '
          f'rig_graph at realtime.priority {priority}, virtual_rig at chrt -f '
          f'{DEVICE_PRIORITY}; files in {folder}', flush=True)
    with StandardLoad(folder / 'load') as load:
        try:
            time.sleep(1.0)
            device, port = start_device(trace, folder / 'virtual_rig.log')
            procs.append(device)
            reader = TraceFollower(trace)
            with host_log.open('wb') as log:
                host = subprocess.Popen(rig_host_command(port, priority, bag),
                                        env=ros_env(domain), stdout=log,
                                        stderr=subprocess.STDOUT)
            procs.insert(0, host)
            device_scheduling = scheduling(device.pid)
            names = {'rig_graph': host.pid, 'virtual_rig': device.pid}

            def rss() -> dict[str, int]:
                try:
                    return {n: rss_kb(p) for n, p in names.items()}
                except RunFailedError:
                    time.sleep(0.2)
                    poll()  # says which process ended, and its log's errors
                    raise

            def poll() -> None:
                stats.feed(reader.new_rows())
                events.feed('rig_graph', logs.new_lines())
                for proc in (host, device):
                    if proc.poll() is not None:
                        ended.append(time.monotonic())
                        events.feed('rig_graph', logs.new_lines())
                        raise RunFailedError(
                            f'{"rig_graph" if proc is host else "virtual_rig"} exited with '
                            f'code {proc.returncode}: {events.why()}')
                load.check()

            deadline = time.monotonic() + START_LIMIT_S
            while stats.phase == 'pre':
                time.sleep(0.2)
                poll()
                if time.monotonic() > deadline:
                    raise RunFailedError(f'no COMMAND applied within {START_LIMIT_S:g} s: '
                                         f'{events.why()}')
            t0 = time.monotonic()
            print(f'  the loop runs ({"; ".join(events.setup) or "no real-time set-up line"}'
                  f'; virtual_rig {device_scheduling})', flush=True)
            next_rss, next_progress = t0, t0 + PROGRESS_PERIOD_S
            deadline = t0 + minutes * 60 + 60.0
            while stats.phase != 'done':
                now = time.monotonic()
                time.sleep(max(0.05, min(TRACE_PERIOD_S, next_rss - now)))
                poll()
                now = time.monotonic()
                if now >= next_rss:
                    samples.append((now - t0, rss()))
                    next_rss += RSS_PERIOD_S
                if now >= next_progress:
                    next_progress += PROGRESS_PERIOD_S
                    print(f'  {(now - t0) / 60:5.1f} min: {progress(stats, events, samples)}',
                          flush=True)
                if now > deadline:
                    raise RunFailedError(f'{minutes:g} min of device ticks did not pass within '
                                         f'{minutes:g} min + 60 s')
            samples.append((time.monotonic() - t0, rss()))
            end_wall = time.time()
        except (RunFailedError, RuntimeError, OSError) as err:
            failure = str(err)
            end_wall = time.time()
        finally:
            t_sigint = time.monotonic()
            killed = stop(procs[:1]) + stop(procs[1:])
            events.feed('rig_graph', logs.new_lines())
            if keep and trace.exists():
                shutil.move(str(trace), str(folder / 'trace.csv'))
            else:
                trace.unlink(missing_ok=True)
    return report(minutes, stats, events, samples, failure, killed, end_wall,
                  bag, min([t_sigint, *ended]) - t0)


def progress(stats: TraceStats, events: LogEvents,
             samples: list[tuple[float, dict[str, int]]]) -> str:
    """The soak so far, in one line."""
    f = stats.figures()
    memory = ', '.join(f'{n} {kb / 1024:.1f} MB' for n, kb in samples[-1][1].items()) \
        if samples else ''
    return (f'applied {100 * f["applied"]:.3f} %, p99 {f["p99_ms"]:.3f} ms, gaps >= '
            f'{GAP_COUNTS[0]}: {f[f"gaps{GAP_COUNTS[0]}"]}, >= {GAP_COUNTS[1]}: '
            f'{f[f"gaps{GAP_COUNTS[1]}"]}, device timeouts {f["timeouts"]}, trips '
            f'{len(events.trips)}, max |theta| {f["max_theta"]:.3f} rad; RSS {memory}')


def report(minutes: float, stats: TraceStats, events: LogEvents,
           samples: list[tuple[float, dict[str, int]]], failure: str | None,
           killed: list[str], end_wall: float, bag: Path, wall_s: float) -> int:
    """Print the soak's results; 0 when every target holds, else 1."""
    f = stats.figures()
    trips = before(events.trips, end_wall)
    if failure:
        print(f'THE SOAK FAILED: {failure}')
    if killed:
        print(f'killed after SIGINT: {", ".join(killed)}')
    balanced = failure is None and stats.phase == 'done' and trips == 0 and \
        f['max_theta'] <= FALL_RAD
    applied_ok = f['applied'] >= TARGETS['applied']
    print(f'soak of {minutes:g} min ({f["armed_ticks"]} ARMED ticks in the window):')
    print(f'  balanced throughout: {"yes" if balanced else "NO"} (trips {trips}, max |theta| '
          f'{f["max_theta"]:.3f} rad, limit {FALL_RAD:g}; ran to the end: '
          f'{"yes" if stats.phase == "done" else "no"})')
    print(f'  device timeouts: {f["timeouts"]} (left ARMED {f["disarms"]}x) '
          f'{"ok" if f["timeouts"] == 0 else "MISSED"}')
    print(f'  applied: {100 * f["applied"]:.3f} % of ARMED ticks (target >= '
          f'{100 * TARGETS["applied"]:g} %) {"ok" if applied_ok else "MISSED"}')
    print(f'  latency at the device: median {f["median_ms"]:.3f} p99 {f["p99_ms"]:.3f} max '
          f'{f["max_ms"]:.3f} ms; gaps >= {GAP_COUNTS[0]}: {f[f"gaps{GAP_COUNTS[0]}"]}, >= '
          f'{GAP_COUNTS[1]}: {f[f"gaps{GAP_COUNTS[1]}"]} (longest {f["longest_gap"]} ticks); '
          f'device late ticks {100 * f["late_ticks"]:.3f} %')
    lines, memory_ok = memory_report(samples)
    for line in lines:
        print(f'  {line}')
    bag_line, bag_ok = bag_report(bag, wall_s)
    print(f'  {bag_line}')
    print(f'load average after: {" ".join(f"{v:.2f}" for v in os.getloadavg())} '
          f'(1, 5, 15 min)')
    good = balanced and f['timeouts'] == 0 and applied_ok and memory_ok and bag_ok
    print('every target holds' if good else 'TARGETS MISSED')
    return 0 if good else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--minutes', type=float, default=30.0)
    parser.add_argument('--keep', type=Path, metavar='DIR',
                        help='keep the bag, the logs and the trace in DIR')
    parser.add_argument('--priority', type=int, default=50,
                        help=f"rig_graph's realtime.priority (1..{DEVICE_PRIORITY - 1})")
    args = parser.parse_args()
    if not 1 <= args.priority < DEVICE_PRIORITY:
        parser.error(f'--priority must be 1..{DEVICE_PRIORITY - 1} (virtual_rig runs at '
                     f'{DEVICE_PRIORITY})')
    if args.minutes <= 0:
        parser.error('--minutes must be > 0')
    with contextlib.ExitStack() as stack:
        if args.keep:
            folder = args.keep
            folder.mkdir(parents=True, exist_ok=True)
        else:
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix='soak_rig_')))
        return soak(args.minutes, args.priority, folder, args.keep is not None)


if __name__ == '__main__':
    sys.exit(main())
