#!/usr/bin/env python3
"""Figures of the firmware on the emulated STM32F405 (firmware/BENCHMARKS.md).

  pit_bench.py [--icount] [--no-pin] [--pings N] [--closed-loop S] [--image ELF]

Starts run-qemu-rig, then over the device link (cip_ros.device.link.SerialLink):
- the round trip of PING to its ACK on the host's clock, N times (spaced 3 ms);
- a closed loop of S seconds: ARM, then every STATE answered at once by a COMMAND
  (a triangle wave of +-1 m/s, as bench/bench.c), while the monitor reports the work
  of each tick (ns of the virtual clock; with --icount, one instruction per ns);
- the device's clock against the host's over the whole session;
- QEMU's CPU time over the closed loop (all its threads, in cores: 1.0 is one CPU).
Run it with the project's venv (it imports cip_ros).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import statistics
import subprocess
import sys
import tempfile
import time

FIRMWARE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(FIRMWARE.parent))

from cip_ros.device import protocol as p  # noqa: E402
from cip_ros.device.link import LinkEvent, SerialLink  # noqa: E402


def cpu_s(pid: int) -> dict[int, float]:
    """CPU time (user + system, s) of each thread of ``pid``."""
    tick = os.sysconf('SC_CLK_TCK')
    times = {}
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            fields = Path(f'/proc/{pid}/task/{tid}/stat').read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        times[int(tid)] = (int(fields[11]) + int(fields[12])) / tick
    return times


def qemu_pid(parent: int) -> int:
    """qemu-system-arm, a child of run-qemu-rig (chrt and taskset exec it)."""
    children = Path(f'/proc/{parent}/task/{parent}/children').read_text().split()
    return next(int(pid) for pid in children
                if Path(f'/proc/{pid}/comm').read_text().strip() == 'qemu-system-arm')


def main(argv: list[str]) -> int:
    """Run the measurements and print them."""
    ap = argparse.ArgumentParser()
    ap.add_argument('--icount', action='store_true')
    ap.add_argument('--no-pin', action='store_true', help="run-qemu-rig's --no-pin")
    ap.add_argument('--pings', type=int, default=200)
    ap.add_argument('--closed-loop', type=float, default=20.0)
    ap.add_argument('--image', type=Path, default=FIRMWARE / 'build' / 'qemu' / 'cip_qemu.elf')
    args = ap.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix='pit-bench-'))
    monitor = folder / 'monitor.txt'
    command = [str(FIRMWARE / 'qemu' / 'run-qemu-rig'), '--image', str(args.image),
               '--monitor-log', str(monitor)] + (['--icount'] if args.icount else []) + \
              (['--no-pin'] if args.no_pin else [])
    qemu = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    assert qemu.stdout is not None
    path = qemu.stdout.readline().strip()
    qemu.stdout.readline()
    states: list[tuple[int, p.State]] = []
    replies: list[tuple[int, p.Message]] = []
    answer = [False]
    k = [0]

    def on_item(rx_ns: int, item: object) -> None:
        if isinstance(item, p.State):
            states.append((rx_ns, item))
            if answer[0] and item.mode == p.DeviceMode.ARMED:
                phase = k[0] % 400
                tri = phase - 100 if phase < 200 else 300 - phase
                k[0] += 1
                link.send(p.Command(0, tri * 800_000, p.wrap_u32(item.t_us + 100_000),
                                    item.seq))
        elif not isinstance(item, LinkEvent):
            replies.append((rx_ns, item))  # type: ignore[arg-type]

    def request(message: p.Message) -> tuple[int, int, p.Message]:
        sent = time.monotonic_ns()
        seq = link.send(message).seq
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            for rx_ns, r in replies:
                if getattr(r, 'request_seq', None) == seq:
                    return sent, rx_ns, r
            time.sleep(0.0002)
        raise RuntimeError(f'no reply to {message!r}')

    try:
        link = SerialLink(path, on_item=on_item)
        with link:
            request(p.Identify(0))
            rtt = []
            for _ in range(args.pings):
                sent, rx_ns, _ = request(p.Ping(0))
                rtt.append((rx_ns - sent) / 1e3)
                time.sleep(0.003)
            request(p.Configure(0, 84_000_000, 1_600_000, 1_600_000, 200_000, 0))
            first = len(states)
            answer[0] = True
            request(p.Arm(0, states[-1][1].t_us))
            emulator = qemu_pid(qemu.pid)
            cpu0, wall0 = cpu_s(emulator), time.monotonic()
            time.sleep(args.closed_loop)
            cpu1, wall1 = cpu_s(emulator), time.monotonic()
            answer[0] = False
            loop = [s for _, s in states[first:] if s.mode == p.DeviceMode.ARMED]
            counters = link.counters()
        a, b = states[10], states[-1]
        ratio = p.diff_u32(b[1].t_us, a[1].t_us) * 1e3 / (b[0] - a[0])
    finally:
        qemu.terminate()
        qemu.wait()
    rows = [[int(v) for v in line.split()] for line in monitor.read_text().splitlines()
            if line and not line.startswith('#')]
    armed = [r for r in rows if r[2] == p.DeviceMode.ARMED and r[5] == r[4]]
    applied = sum(1 for s in loop if s.status & p.Status.COMMAND_APPLIED)
    rtt.sort()
    print(f'mode: {"-icount shift=0,sleep=on" if args.icount else "no -icount (wall clock)"}')
    print(f'PING round trip over {len(rtt)}: median {statistics.median(rtt):.0f} us, '
          f'p10 {rtt[len(rtt) // 10]:.0f}, p90 {rtt[len(rtt) * 9 // 10]:.0f}, '
          f'max {rtt[-1]:.0f} us')
    print(f'device clock / host clock over {(b[0] - a[0]) * 1e-9:.1f} s: {ratio:.7f} '
          f'({(ratio - 1) * 1e6:+.1f} ppm)')
    if armed:
        per_tick = [r[13] / r[4] for r in armed]
        print(f'closed loop: {len(loop)} ARMED STATEs, COMMAND applied at '
              f'{applied / max(1, len(loop)):.1%} of them; work per tick (ns of virtual '
              f'time{", = instructions" if args.icount else ""}): mean '
              f'{statistics.mean(per_tick):.0f}, median of 10-tick means '
              f'{statistics.median(per_tick):.0f}, worst tick {max(r[12] for r in armed)}')
    idle = [r for r in rows if r[2] == p.DeviceMode.DISARMED]
    if idle:
        mean_idle = statistics.mean(r[13] / r[4] for r in idle)
        print(f'DISARMED ticks (STATE only): mean work {mean_idle:.0f}, '
              f'worst {max(r[12] for r in idle)}')
    threads = sorted((cpu1[t] - cpu0.get(t, 0.0)) / (wall1 - wall0) for t in cpu1)
    print(f'QEMU CPU over the closed loop: {sum(threads):.2f} cores (threads: '
          f'{", ".join(f"{v:.2f}" for v in reversed(threads) if v >= 0.005)})')
    print(f'link: {counters.seq_gaps} gaps, {counters.crc_errors} CRC errors, '
          f'{counters.frames_tx} frames sent')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
