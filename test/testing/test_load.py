"""The standard load runs what it says, and leaves nothing behind."""

from __future__ import annotations

import os
from pathlib import Path
import time

from cip_ros.testing.load import commands, DISK_BLOCK_BYTES, StandardLoad


def _cpu_s(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _written_bytes(pid: int) -> int:
    fields = dict(line.split(': ') for line in Path(f'/proc/{pid}/io').read_text().splitlines())
    return int(fields['wchar'])


def test_one_busy_process_per_core_a_disk_writer_and_memory_churn(tmp_path: Path) -> None:
    cores = len(os.sched_getaffinity(0))
    assert sorted(commands(tmp_path)) == sorted([*(f'busy{k}' for k in range(cores)),
                                                 'disk', 'memory'])
    with StandardLoad(tmp_path) as load:
        time.sleep(2.0)
        load.check()
        pids = {name: p.pid for name, p in load.processes.items()}
        assert all(_cpu_s(pid) > 0.2 for name, pid in pids.items() if name.startswith('busy'))
        assert _written_bytes(pids['disk']) > DISK_BLOCK_BYTES  # written, whatever the disk
        assert _cpu_s(pids['memory']) > 0.1
    assert all(p.returncode is not None for p in load.processes.values())
    assert not list(tmp_path.glob('cip_ros_load_*.bin'))
