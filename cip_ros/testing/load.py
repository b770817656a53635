"""The standard load: what a lab's PC runs beside the loop, made the same every time.

A rig's host is never idle: a browser, a compiler, RViz, a second recording. The
benchmarks and the tests that must hold on a busy machine run beside this load (ROS-free):

- one busy process per core, at normal priority, each spinning on arithmetic;
- a disk writer: 64 MB files written in 1 MB blocks, each file fsync'd, deleted, again;
- memory churn: 256 MB allocated and every page touched, freed, again.

    with StandardLoad(folder):      # in a benchmark or a test
        ...

    python -m cip_ros.testing.load [--seconds S] [--folder DIR]   # beside anything

The load's processes end with the block (or the command), and with the process that
started them if it dies first.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time
from types import TracebackType

BUSY = 'x = 1\nwhile True:\n    x = x * 3 % 1000003\n'
DISK_FILE_BYTES = 64 << 20
DISK_BLOCK_BYTES = 1 << 20
CHURN_BYTES = 256 << 20
PAGE = 4096


def _disk_writer(folder: str) -> str:
    return (f'import os\nblock = os.urandom({DISK_BLOCK_BYTES})\n'
            f'path = os.path.join({folder!r}, "cip_ros_load_%d.bin" % os.getpid())\n'
            'while True:\n'
            '    with open(path, "wb") as out:\n'
            f'        for _ in range({DISK_FILE_BYTES // DISK_BLOCK_BYTES}):\n'
            '            out.write(block)\n'
            '        out.flush()\n'
            '        os.fsync(out.fileno())\n'
            '    os.unlink(path)\n')


CHURN = (f'while True:\n    block = bytearray({CHURN_BYTES})\n'
         f'    block[::{PAGE}] = b"\\x01" * ({CHURN_BYTES} // {PAGE})\n'
         '    del block\n')
"""Every page written, so the kernel must find and zero it (a calloc'd block is not)."""


def commands(folder: Path, cores: int | None = None) -> dict[str, list[str]]:
    """The load's processes: name -> command line."""
    cores = cores or len(os.sched_getaffinity(0))
    python = [sys.executable, '-c']
    out = {f'busy{k}': [*python, BUSY] for k in range(cores)}
    out['disk'] = [*python, _disk_writer(str(folder))]
    out['memory'] = [*python, CHURN]
    return out


def _die_with_parent() -> None:
    libc = ctypes.util.find_library('c')
    if libc:
        ctypes.CDLL(libc).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # normal, whoever starts it


class StandardLoad:
    """The standard load for the life of a ``with`` block (see the module)."""

    def __init__(self, folder: Path | None = None, cores: int | None = None) -> None:
        self._own: tempfile.TemporaryDirectory[str] | None = None
        if folder is None:
            self._own = tempfile.TemporaryDirectory(prefix='cip_ros_load_')
            folder = Path(self._own.name)
        self.folder = folder
        self.cores = cores
        self.processes: dict[str, subprocess.Popen[bytes]] = {}

    def __enter__(self) -> StandardLoad:
        self.folder.mkdir(parents=True, exist_ok=True)
        for name, command in commands(self.folder, self.cores).items():
            self.processes[name] = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent)
        return self

    def check(self) -> None:
        """Raise RuntimeError when a process of the load has ended (the load is not on)."""
        ended = {n: p.returncode for n, p in self.processes.items() if p.poll() is not None}
        if ended:
            raise RuntimeError(f'the standard load lost processes {ended} (exit codes)')

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        for process in self.processes.values():
            if process.poll() is None:
                process.kill()
        for process in self.processes.values():
            process.wait()
        for leftover in self.folder.glob('cip_ros_load_*.bin'):
            leftover.unlink(missing_ok=True)
        if self._own is not None:
            self._own.cleanup()


def main(argv: list[str] | None = None) -> int:
    """Run the standard load until the time is up or the process is stopped."""
    parser = argparse.ArgumentParser(prog='python -m cip_ros.testing.load',
                                     description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=0.0,
                        help='how long (0: until SIGINT or SIGTERM)')
    parser.add_argument('--folder', type=Path, default=None,
                        help="the disk writer's folder (default: a temporary one)")
    args = parser.parse_args(argv)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    with StandardLoad(args.folder) as load:
        print(f'standard load: {len(load.processes) - 2} busy processes, a disk writer in '
              f'{load.folder}, {CHURN_BYTES >> 20} MB of memory churn', flush=True)
        deadline = time.monotonic() + args.seconds if args.seconds > 0 else float('inf')
        try:
            while not stop and time.monotonic() < deadline:
                load.check()
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == '__main__':
    sys.exit(main())
