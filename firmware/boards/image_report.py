#!/usr/bin/env python3
"""Flash, RAM and worst stack of an STM32F4 image, from its ELF and gcc's call graph.

  image_report.py --flash BYTES --ram BYTES IMAGE.elf OBJ_DIR

Flash is what the image puts in flash (vector table, code, read-only data, the initial
values of .data); RAM is .data + .bss, the stack comes on top. The stack figure is the
deepest call chain of the .ci files that -fcallgraph-info=su writes (each function's
frame, static or bounded), from reset_handler, plus the deepest chain of each interrupt
handler and one exception frame (104 bytes with the FPU state) for each, as if every
handler preempted every other: an upper bound. Functions without a .ci entry (newlib's
memcpy, memset and libm, libgcc's soft-float routines) are listed and count 0.
"""

from __future__ import annotations

import argparse
from functools import cache
from pathlib import Path
import re
import subprocess
import sys

NODE = re.compile(r'node: \{ title: "([^"]+)" label: "[^\\"\n]*\\n[^\\"\n]*'
                  r'(?:\\n(\d+) bytes \(([^)]*)\))?')
EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
ROOTS = ('reset_handler',)
HANDLERS = ('SysTick_Handler', 'TIM5_IRQHandler', 'USART1_IRQHandler', 'USART2_IRQHandler',
            'hard_fault_handler')
EXCEPTION_FRAME = 104  # ARMv7-M B1.5.7: 8 words, plus 18 of FPU state


def sections(elf: Path) -> dict[str, int]:
    """Section sizes of the ELF (arm-none-eabi-size -A)."""
    out = subprocess.run(['arm-none-eabi-size', '-A', str(elf)], capture_output=True,
                         text=True, check=True).stdout
    sizes = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    return sizes


def main(argv: list[str]) -> int:
    """Print the report; 1 if the image does not fit."""
    p = argparse.ArgumentParser()
    p.add_argument('--flash', type=int, required=True)
    p.add_argument('--ram', type=int, required=True)
    p.add_argument('elf', type=Path)
    p.add_argument('objects', type=Path)
    args = p.parse_args(argv)
    s = sections(args.elf)
    flash = sum(s.get(k, 0) for k in ('.isr_vector', '.text', '.ARM.exidx', '.data'))
    ram = s.get('.data', 0) + s.get('.bss', 0)
    frames: dict[str, int] = {}
    kinds: dict[str, str] = {}
    calls: dict[str, set[str]] = {}
    for ci in sorted(args.objects.rglob('*.ci')):
        text = ci.read_text()
        for name, size, kind in NODE.findall(text):
            if size:
                frames[name] = int(size)
                kinds[name] = kind
        for src, dst in EDGE.findall(text):
            calls.setdefault(src, set()).add(dst)
    unknown: set[str] = set()

    @cache
    def deepest(name: str) -> tuple[int, tuple[str, ...]]:
        if name not in frames:
            unknown.add(name)
            return 0, ()
        best: tuple[int, tuple[str, ...]] = (0, ())
        for callee in calls.get(name, ()):
            if callee != name:
                best = max(best, deepest(callee))
        return frames[name] + best[0], (name, *best[1])

    main_depth, main_chain = deepest(ROOTS[0])
    handlers = [(h, *deepest(h)) for h in HANDLERS if h in frames]
    total = main_depth + sum(d + EXCEPTION_FRAME for _, d, _ in handlers)
    dynamic = sorted(n for n, k in kinds.items() if 'dynamic' in k and 'bounded' not in k)
    print(f'flash {flash} bytes of {args.flash} ({100.0 * flash / args.flash:.1f} %), '
          f'RAM {ram} bytes of {args.ram} ({100.0 * ram / args.ram:.1f} %) before the stack')
    print(f'stack: main chain {main_depth} bytes ({" > ".join(main_chain)})')
    for h, d, chain in handlers:
        print(f'stack: {h} {d} bytes + {EXCEPTION_FRAME} exception frame ({" > ".join(chain)})')
    print(f'stack: worst {total} bytes (every handler nested); RAM with it {ram + total} bytes')
    if dynamic:
        print(f'stack: unbounded dynamic frames: {", ".join(dynamic)}')
    print(f'stack: not counted (no call graph): {", ".join(sorted(unknown)) or "none"}')
    if flash > args.flash or ram + total > args.ram:
        print('image_report: error: the image does not fit', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
