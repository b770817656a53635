"""Speed of the device codec: encode + decode of one STATE frame, and the other paths.

    .venv/bin/python benchmarks/bench_codec.py [--runs 7] [--number 20000]

Each figure is the median over ``--runs`` runs of the mean time per call over
``--number`` calls (``timeit``). The target is encode + decode of a STATE <= 20 us.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import timeit

from cip_ros.device import codec
from cip_ros.device import protocol as p

TARGET_US = 20.0


def _median_us(fn: object, runs: int, number: int) -> float:
    times = timeit.repeat(fn, number=number, repeat=runs)  # type: ignore[arg-type]
    return statistics.median(times) / number * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=7, help='runs (default 7)')
    parser.add_argument('--number', type=int, default=20000, help='calls per run')
    args = parser.parse_args(argv)
    state = p.State(1009, 1_006_000, 10856, 526, 7976, 8_000_000, 1002, 1_006_125, 1, 0x23, 0,
                    3, 43)
    command = p.Command(1003, 8_000_000, 1_026_000, 1009)
    state_frame = codec.encode(state)[:-1]
    command_frame = codec.encode(command)[:-1]
    buffer = codec.FrameBuffer(synced=True)
    stream = codec.encode(state)
    cases = {
        'STATE encode + decode': lambda: codec.decode(codec.encode(state)[:-1]),
        'STATE encode': lambda: codec.encode(state),
        'STATE decode': lambda: codec.decode(state_frame),
        'STATE split + decode (FrameBuffer)': lambda: codec.decode(buffer.feed(stream)[0]),
        'COMMAND encode (seq given) + decode': lambda: codec.decode(
            codec.encode(command, 77)[:-1]),
        'COMMAND decode': lambda: codec.decode(command_frame),
    }
    print(f'device codec, median of {args.runs} runs x {args.number} calls (us per call)')
    figures = {}
    for name, fn in cases.items():
        figures[name] = _median_us(fn, args.runs, args.number)
        print(f'  {name:38s} {figures[name]:7.2f} us')
    both = figures['STATE encode + decode']
    verdict = 'meets' if both <= TARGET_US else 'MISSES'
    print(f'STATE encode + decode {both:.2f} us {verdict} the {TARGET_US:g} us target')
    return 0 if both <= TARGET_US else 1


if __name__ == '__main__':
    sys.exit(main())
