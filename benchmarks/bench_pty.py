"""The round-trip floor of the device link over a pseudo-terminal.

    .venv/bin/python benchmarks/bench_pty.py [--seconds 10] [--runs 1]
        [--device echo|rig] [--host callback|queue]

``--device echo`` (default): a minimal device in its own process sends a STATE every
1 ms (absolute deadlines) and, for each COMMAND, takes its arrival time minus the send
time of the STATE it answers (``state_seq``): STATE sent -> COMMAND received, at the
device, on one clock. The host is ``SerialLink``; it answers each STATE from the
reader thread's callback (``--host callback``, the floor) or from a main thread
reading the link's queue (``--host queue``, as a node's executor would). The device
also reports the one-way latency (STATE sent -> received by the host), since both
ends read CLOCK_MONOTONIC.

``--device rig``: the virtual device (``virtual_rig``, its crystal ``--drift-ppm``
fast), armed, with the latency taken as the specification says (section 7.6:
``command_rx_us`` minus the answered STATE's ``t_us``, device clock only) and the clock
mapping's estimate at the end (offset uncertainty, drift against the true one).

Figures are nearest-rank percentiles (``cip_ros.core.stats``) over each run.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import threading
import time
import tty
from typing import Any

from cip_ros.core.stats import LatencyHistogram
from cip_ros.device import codec
from cip_ros.device import protocol as p
from cip_ros.device.clock import DeviceClock
from cip_ros.device.errors import LinkError
from cip_ros.device.link import LinkEvent, SerialLink

PERIOD_NS = 1_000_000
RING = 4096


def serve_echo(seconds: float) -> int:
    """The minimal device: STATE at 1 kHz, COMMAND arrival times, results as JSON."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    print(os.ttyname(slave), flush=True)
    sent_ns = [0] * RING
    buffer = codec.FrameBuffer(synced=True)
    round_trip = LatencyHistogram(bin_ns=1_000)
    replies = late = states = 0
    started = False
    start = next_tick = time.monotonic_ns()
    seq = 0
    while True:
        now = time.monotonic_ns()
        if started and now - start >= seconds * 1e9:
            break
        if now >= next_tick:
            if started:
                frame = codec.encode(p.State(seq, p.wrap_u32(now // 1000), 0, 0, 0, 0, 0, 0,
                                             1, 0, 0, 0, 0))
                sent_ns[seq % RING] = time.monotonic_ns()
                try:
                    os.write(master, frame)
                    states += 1
                except BlockingIOError:
                    pass
                seq += 1
            next_tick += PERIOD_NS
            continue
        readable, _, _ = select.select([master], [], [], (next_tick - now) / 1e9)
        if not readable:
            continue
        rx = time.monotonic_ns()
        try:
            data = os.read(master, 4096)
        except (BlockingIOError, OSError):
            continue
        if not started:
            started = True  # the host is there: measure from now on
            start = next_tick = rx
            continue
        for raw in buffer.feed(data):
            message = codec.decode(raw)
            if isinstance(message, p.Command) and 0 <= seq - message.state_seq < RING:
                delay = rx - sent_ns[message.state_seq % RING]
                round_trip.add(delay)
                replies += 1
                late += delay > PERIOD_NS
    os.close(master)
    os.close(slave)
    print(json.dumps(_figures(round_trip) | {'states': states, 'replies': replies,
                                             'late': late}))
    return 0


def _figures(hist: LatencyHistogram) -> dict[str, Any]:
    return {'n': hist.count, 'median_us': hist.percentile_ns(50) / 1e3,
            'p99_us': hist.percentile_ns(99) / 1e3, 'max_us': hist.largest_ns / 1e3}


def _start(args: list[str]) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    path = proc.stdout.readline().strip()
    if not path:
        raise SystemExit(f'{args[1:]} printed no path')
    return proc, path


def run_echo(seconds: float, host_mode: str) -> dict[str, Any]:
    proc, path = _start([sys.executable, __file__, '--serve-echo', str(seconds)])
    one_way = LatencyHistogram(bin_ns=1_000)  # filled by one thread only

    def answer(rx_ns: int, message: p.Message | LinkEvent) -> None:
        if isinstance(message, p.State):
            try:
                link.send(p.Command(0, 0, 0, message.seq))
            except LinkError:  # the device has finished and stopped reading
                return
            one_way.add(p.wrap_i32(rx_ns // 1000 - message.t_us) * 1000)

    link = SerialLink(path, on_item=answer if host_mode == 'callback' else None,
                      stale_after_ms=0.0)
    link.open()
    link.send(p.Ping(0))  # starts the device's clock
    stop = threading.Event()
    if host_mode == 'queue':
        def serve() -> None:
            while not stop.is_set():
                item = link.get(0.1)
                if item is not None:
                    answer(*item)
        worker = threading.Thread(target=serve, daemon=True)
        worker.start()
    assert proc.stdout is not None
    result: dict[str, Any] = json.loads(proc.stdout.readline())
    stop.set()
    link.close()
    proc.wait(timeout=30)
    result['one_way'] = _figures(one_way)
    result['link'] = link.counters()._asdict()
    return result


def run_rig(seconds: float, drift_ppm: float) -> dict[str, Any]:
    proc, path = _start([sys.executable, '-m', 'cip_ros.tools.virtual_rig',
                         '--clock-drift-ppm', str(drift_ppm)])
    link = SerialLink(path, stale_after_ms=0.0)
    link.open()
    clock = DeviceClock()
    latency = LatencyHistogram(bin_ns=1_000)
    answered: dict[int, int] = {}  # command seq -> t_us of the STATE it answered
    sent_ns: dict[int, int] = {}
    last_command = -1
    armed = False
    config = p.Configure(0, 84_000_000, 1_680_000, 1_680_000, 1_000_000, 0)
    link.send(config)
    end = time.monotonic() + seconds + 2.0
    states = 0
    while time.monotonic() < end:
        item = link.get(0.1)
        if item is None:
            continue
        rx_ns, message = item
        if isinstance(message, p.Nak):
            raise SystemExit(f'virtual_rig refused a request: {message}')
        if not isinstance(message, p.State):
            continue
        states += 1
        clock.add_device_to_host(message.t_us, rx_ns)
        if not armed:
            if message.status & p.Status.CONFIGURED and message.mode == p.DeviceMode.DISARMED:
                link.send(p.Arm(0, message.t_us))
            armed = message.mode == p.DeviceMode.ARMED
            continue
        n = message.command_seq
        if n != last_command and n in answered:
            latency.add(p.diff_u32(message.command_rx_us, answered.pop(n)) * 1000)
            clock.add_host_to_device(sent_ns.pop(n), message.command_rx_us)
            last_command = n
        sent = link.send(p.Command(0, 0, p.wrap_u32(message.t_us + 1_000_000), message.seq))
        answered[sent.seq] = message.t_us
        sent_ns[sent.seq] = sent.host_tx_ns
        for old in [k for k in answered if p.diff_u32(sent.seq, k) > 100]:
            answered.pop(old)
            sent_ns.pop(old, None)
    link.close()
    proc.terminate()
    proc.wait(timeout=30)
    estimate = clock.estimate()
    return _figures(latency) | {
        'states': states, 'clock_uncertainty_us': estimate.uncertainty_ns / 1e3,
        'clock_drift_ppm': estimate.drift_ppm, 'link': link.counters()._asdict()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='length of a run (s)')
    parser.add_argument('--runs', type=int, default=1, help='runs (default 1)')
    parser.add_argument('--device', choices=('echo', 'rig'), default='echo')
    parser.add_argument('--host', choices=('callback', 'queue'), default='callback',
                        help='echo: answer in the reader thread or from the queue')
    parser.add_argument('--drift-ppm', type=float, default=50.0,
                        help="rig: how fast the virtual device's crystal runs (ppm)")
    parser.add_argument('--serve-echo', type=float, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve_echo is not None:
        return serve_echo(args.serve_echo)
    print(f'pty round trip, device {args.device}, host {args.host}, '
          f'{args.runs} x {args.seconds:g} s (us, nearest rank)')
    for run in range(args.runs):
        if args.device == 'echo':
            r = run_echo(args.seconds, args.host)
            print(f'  run {run + 1}: STATE sent -> COMMAND received at the device: '
                  f'median {r["median_us"]:.0f} p99 {r["p99_us"]:.0f} max {r["max_us"]:.0f} '
                  f'({r["replies"]} of {r["states"]} STATEs answered, {r["late"]} after '
                  f'1 ms); one way device -> host: median {r["one_way"]["median_us"]:.0f} '
                  f'p99 {r["one_way"]["p99_us"]:.0f}')
        else:
            r = run_rig(args.seconds, args.drift_ppm)
            print(f'  run {run + 1}: t_us -> command_rx_us (spec 7.6): median '
                  f'{r["median_us"]:.0f} p99 {r["p99_us"]:.0f} max {r["max_us"]:.0f} '
                  f'({r["n"]} commands, {r["states"]} STATEs); clock mapping: uncertainty '
                  f'+-{r["clock_uncertainty_us"]:.0f} us, host against device '
                  f'{r["clock_drift_ppm"]:+.1f} ppm (true {-args.drift_ppm:+.1f}); bad frames '
                  f'{r["link"]["crc_errors"] + r["link"]["framing_errors"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
