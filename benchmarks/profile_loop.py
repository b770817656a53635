"""Where the composed loop's CPU goes: per node and per callback, per sample.

    .venv/bin/python benchmarks/profile_loop.py [--mode realtime|lockstep] [--seconds 10]
        [--record] [--cprofile N]

Runs the composed graph (sim_graph's layout) with ``CIP_ROS_PROFILE=1``, which counts the
thread CPU time of every guarded callback (``time.thread_time_ns``: CPU time, so another
load on the machine does not inflate it), and prints, per callback, its calls and CPU per
call and per loop sample, then the process CPU per sample and the part outside the
callbacks (rclpy's executor, serialisation and Fast DDS). ``--cprofile N`` also prints
cProfile's N most expensive functions by own time.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import resource
import sys
import tempfile

os.environ['CIP_ROS_PROFILE'] = '1'

from rclpy.node import Node  # noqa: E402

from cip_ros.graph.description import GraphArguments  # noqa: E402
from cip_ros.nodes.plant_sim import PlantSim  # noqa: E402
from cip_ros.nodes.sim_graph import compose, plant_finished  # noqa: E402
from cip_ros.ros.base import CALLBACK_CPU  # noqa: E402
from cip_ros.ros.spin import spin_nodes  # noqa: E402


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def run(mode: str, seconds: float, profile: cProfile.Profile | None,
        bag: str = '') -> tuple[int, float]:
    """One composed run (recorded into ``bag`` when given); (samples, process CPU s)."""
    os.environ['ROS_DOMAIN_ID'] = str(40 + os.getpid() % 40)
    created: list[Node] = []
    cpu0 = _cpu_s()
    if profile is not None:
        profile.enable()
    graph = GraphArguments(mode=mode, record=bool(bag), bag_path=bag)
    code = spin_nodes(compose(graph, created=created),
                      ['profile_loop', '--ros-args', '-p', f'sim.duration_s:={seconds}'],
                      until=plant_finished)
    if profile is not None:
        profile.disable()
    cpu = _cpu_s() - cpu0
    assert code == 0
    plant = created[0]
    assert isinstance(plant, PlantSim)
    return plant.rig.plant.sample, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime')
    parser.add_argument('--seconds', type=float, default=10.0)
    parser.add_argument('--cprofile', type=int, default=0, metavar='N')
    parser.add_argument('--record', action='store_true', help='with the recorder')
    args = parser.parse_args()
    profile = cProfile.Profile() if args.cprofile else None
    with tempfile.TemporaryDirectory() as tmp:
        samples, cpu = run(args.mode, args.seconds, profile,
                           f'{tmp}/bag' if args.record else '')
    print(f'{args.mode}, composed, {args.seconds:g} s: {samples} samples, process CPU '
          f'{cpu / samples * 1e6:.1f} us per sample')
    rows = sorted(CALLBACK_CPU.items(), key=lambda kv: -kv[1][1])
    total = 0
    print(f'{"node":<16} {"callback":<34} {"calls":>8} {"us/call":>8} {"us/sample":>10}')
    for (node, name), (calls, ns) in rows:
        total += ns
        if calls:
            print(f'{node:<16} {name:<34} {calls:>8} {ns / calls * 1e-3:>8.1f} '
                  f'{ns / samples * 1e-3:>10.1f}')
    print(f'callbacks: {total / samples * 1e-3:.1f} us per sample; outside them (executor, '
          f'serialisation, DDS, threads): {(cpu * 1e9 - total) / samples * 1e-3:.1f} us')
    if profile is not None:
        text = io.StringIO()
        pstats.Stats(profile, stream=text).sort_stats('tottime').print_stats(args.cprofile)
        print(text.getvalue(), file=sys.stdout)


if __name__ == '__main__':
    main()
