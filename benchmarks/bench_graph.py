"""Speed and timing of the node graph; prints every run's figures and the medians.

    .venv/bin/python benchmarks/bench_graph.py [--runs 3] [--seconds 10]

1. lock-step, composed (sim_graph layout): the 50 s stabilisation scenario; speed
   factor = simulated time / wall time from the first sample to the last; then the same
   with the recorder writing every topic into a bag (``recorded``).
2. real time, composed: the fraction of 1 ms cycles that ran at a new command
   (``applied``), and of those that ran at the reply to their own sample
   (``in_time``), end-to-end latency measured at the plant (encoder sample stamp ->
   stepper command received, every reply), CPU cores used by the process during the run.
3. real time, five processes (as ``ros2 run`` starts them): the same figures, CPU
   summed over the five processes, plus the controller's trips (from its log) and the
   processes that did not stop within 20 s of SIGINT (killed) and those that exited non-zero
   (a node that could not be destroyed within spin.SHUTDOWN_LIMIT_S exits 1).
Each run uses its own ROS_DOMAIN_ID.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import re
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

from rclpy.node import Node

from cip_ros.graph.description import describe, GraphArguments, ros_arguments
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.nodes.sim_graph import compose, plant_finished
from cip_ros.ros.spin import spin_nodes

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / 'config' / 'cip_ros.yaml')
LOOP = ('encoder_driver', 'state_estimator', 'controller', 'stepper_driver')


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def composed(mode: str, seconds: float, domain: int, bag: Path | None = None
             ) -> dict[str, float]:
    """One in-process run (recorded into ``bag`` when given); figures from the plant."""
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    marks: dict[str, float] = {}
    created: list[Node] = []
    graph = GraphArguments(record=bag is not None, bag_path=str(bag) if bag else '')
    factories = compose(graph, created=created)
    make_plant = factories[0]

    def plant() -> Node:
        node = make_plant()
        assert isinstance(node, PlantSim)
        publish = node._publish_sample

        def first_publish() -> None:
            if 'start' not in marks:
                marks['start'], marks['cpu0'] = time.perf_counter(), _cpu_s()
            publish()
        node._publish_sample = first_publish  # type: ignore[method-assign]
        node.finished.add_done_callback(
            lambda _: marks.update(end=time.perf_counter(), cpu1=_cpu_s()))
        return node

    factories[0] = plant
    code = spin_nodes(factories, ['--ros-args', '--params-file', PARAMS,
                                  '-p', f'mode:={mode}', '-p', f'sim.duration_s:={seconds}'],
                      until=plant_finished)
    assert code == 0
    node = created[0]
    assert isinstance(node, PlantSim)
    wall = marks['end'] - marks['start']
    stats = node.cycle_statistics()
    return {'wall_s': wall, 'speed_x': seconds / wall, 'applied': stats['applied_fraction'],
            'in_time': stats['in_time_fraction'],
            'latency_median_ms': stats['latency_median_ms'],
            'latency_p99_ms': stats['latency_p99_ms'],
            'cpu_cores': (marks['cpu1'] - marks['cpu0']) / wall}


def proc_cpu_s(pids: list[int]) -> float:
    """CPU seconds (user + system) the processes ``pids`` have used so far."""
    total = 0.0
    tick = os.sysconf('SC_CLK_TCK')
    for pid in pids:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def five_commands(seconds: float, extra: dict[str, Any] | None = None
                  ) -> dict[str, list[str]]:
    """The command lines of the five real-time processes, as the launch file starts them.

    Executable name -> command line, in the order to start them: the four loop nodes,
    then plant_sim. ``extra``: further ``-p`` parameters for every node.
    """
    bindir = Path(sys.executable).parent
    args = GraphArguments(params_file=PARAMS, mode='realtime',
                          extra={'sim.duration_s': seconds, **(extra or {})})
    launches = {n.name: n for n in describe(args)}
    return {exe: [str(bindir / exe), *ros_arguments(launches[exe], args)]
            for exe in (*LOOP, 'plant_sim')}


def five_processes(seconds: float, domain: int, logdir: Path) -> dict[str, float]:
    """Five processes in real time, started as the launch file starts them.

    Each process gets the command line of the graph description; the figures come from
    the plant's closing log line.
    """
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    commands = five_commands(seconds)
    procs = [subprocess.Popen(commands[exe], env=env, stdout=(logdir / f'{exe}.log').open('wb'),
                              stderr=subprocess.STDOUT) for exe in LOOP]
    plant_log = logdir / 'plant_sim.log'
    plant = subprocess.Popen(commands['plant_sim'], env=env,
                             stdout=plant_log.open('wb'), stderr=subprocess.STDOUT)
    pids = [p.pid for p in (*procs, plant)]
    # Measure CPU over the middle of the run (after start-up and discovery).
    while 'realtime plant' not in plant_log.read_text() and plant.poll() is None:
        time.sleep(0.05)
    time.sleep(min(3.0, seconds / 3))
    cpu0, t0 = proc_cpu_s(pids), time.perf_counter()
    time.sleep(seconds / 3)
    cpu1, t1 = proc_cpu_s(pids), time.perf_counter()
    plant.wait(timeout=seconds + 60)
    for p in procs:
        p.send_signal(signal.SIGINT)
    hung = 0
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            hung += 1
            print(f'  {Path(p.args[0]).name} did not stop within 20 s of SIGINT; SIGKILL',
                  file=sys.stderr)
            p.kill()
            p.wait()
    text = plant_log.read_text()
    m = re.search(r'(\d+) commands applied, (\d+) missed \((\d+) in their own cycle', text)
    lat = re.search(r'end-to-end latency median ([\d.]+) ms, p99 ([\d.]+) ms', text)
    assert m is not None, text
    applied, missed, in_time = int(m.group(1)), int(m.group(2)), int(m.group(3))
    return {'applied': applied / (applied + missed), 'in_time': in_time / (applied + missed),
            'latency_median_ms': float(lat.group(1)) if lat else float('nan'),
            'latency_p99_ms': float(lat.group(2)) if lat else float('nan'),
            'cpu_cores': (cpu1 - cpu0) / (t1 - t0), 'hung_on_sigint': hung,
            'nonzero_exits': sum(1 for p in procs if p.returncode != 0),
            'controller_trips': (logdir / 'controller.log').read_text().count('tripped:')}


def _print(title: str, rows: list[dict[str, float]]) -> None:
    print(title)
    for key in rows[0]:
        values = [r[key] for r in rows]
        shown = ', '.join(f'{v:.4g}' for v in values)
        print(f'  {key}: {shown}; median {statistics.median(values):.4g}')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=3)
    parser.add_argument('--seconds', type=float, default=10.0,
                        help='length of each real-time run (s)')
    parser.add_argument('--only', choices=('lockstep', 'recorded', 'composed', 'five'),
                        action='append')
    args = parser.parse_args()
    only = set(args.only or ('lockstep', 'recorded', 'composed', 'five'))
    domain = 60 + os.getpid() % 30
    logdir = Path('/tmp') / f'cip_bench_{os.getpid()}'
    logdir.mkdir(exist_ok=True)
    if 'lockstep' in only:
        rows = [composed('lockstep', 50.0, domain + i) for i in range(args.runs)]
        _print('lock-step, composed, 50 s stabilisation (target speed_x >= 5)',
               [{k: r[k] for k in ('wall_s', 'speed_x', 'cpu_cores')} for r in rows])
    if 'recorded' in only:
        with tempfile.TemporaryDirectory() as tmp:
            rows = [composed('lockstep', 50.0, domain + 5 + i, Path(tmp) / f'bag{i}')
                    for i in range(args.runs)]
        _print('lock-step, composed, with the recorder, 50 s stabilisation (target speed_x '
               '>= 4)', [{k: r[k] for k in ('wall_s', 'speed_x', 'cpu_cores')} for r in rows])
    if 'composed' in only:
        rows = [composed('realtime', args.seconds, domain + 10 + i) for i in range(args.runs)]
        _print(f'real time, composed, {args.seconds:g} s (targets: applied >= 0.995, '
               'latency median <= 0.5 ms, p99 <= 1 ms, cpu_cores <= 0.6)',
               [{k: r[k] for k in ('applied', 'in_time', 'latency_median_ms',
                                   'latency_p99_ms', 'cpu_cores')} for r in rows])
    if 'five' in only:
        rows = [five_processes(args.seconds, domain + 20 + i, logdir) for i in range(args.runs)]
        _print(f'real time, five processes, {args.seconds:g} s (targets: applied >= 0.98, '
               'latency p99 <= 3 ms)', rows)


if __name__ == '__main__':
    main()
