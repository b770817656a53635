"""The composed graph with its real-time set-up on: granted, and refused.

Granted, the loop's threads run in SCHED_FIFO and the nodes' /diagnostics say so. Refused
(the graph run without the rights a user lacks), each refusal is one line with its fix,
the nodes report WARN with it, and the scenario runs to its end at normal priority.
"""

from __future__ import annotations

import os
from pathlib import Path
import resource
import shutil
import subprocess
import sys
from typing import Any

from graph_tools import fresh_domain_id, ros_env
import pytest
from rosbags.highlevel import AnyReader

from cip_ros.core.scheduling import LIMITS_FIX, real_time_allowed

DURATION_S = 4.0


def _lower_limits() -> None:
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 << 10, 64 << 10))


def _run(folder: Path, priority: int, without_rights: bool = False) -> tuple[int, str, Path]:
    bag = folder / 'bag'
    # Root without the two capabilities and with a user's default limits: what a lab's
    # account without real-time rights gets.
    prefix = ['setpriv', '--bounding-set', '-sys_nice,-ipc_lock'] if without_rights else []
    out = subprocess.run(
        [*prefix, str(Path(sys.executable).parent / 'sim_graph'), '--record', '--ros-args',
         '-p', 'mode:=realtime', '-p', f'sim.duration_s:={DURATION_S}',
         '-p', f'realtime.priority:={priority}', '-p', f'recorder.bag_path:={bag}'],
        env=ros_env(fresh_domain_id()), capture_output=True, text=True, timeout=120,
        preexec_fn=_lower_limits if without_rights else None)
    return out.returncode, out.stdout + out.stderr, bag


def _statuses(bag: Path, node: str) -> list[tuple[int, str, dict[str, str]]]:
    found = []
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == '/diagnostics']
        for conn, _, raw in reader.messages(connections=connections):
            array: Any = reader.deserialize(raw, conn.msgtype)
            for status in array.status:
                if status.name.startswith(f'{node}:'):
                    found.append((int(status.level), status.message,
                                  {kv.key: kv.value for kv in status.values}))
    return found


@pytest.mark.skipif(not real_time_allowed(),
                    reason='this machine refuses SCHED_FIFO to the tests (no CAP_SYS_NICE, '
                           'RLIMIT_RTPRIO 0): docs/realtime.md says how to grant it')
def test_the_loop_threads_run_in_the_real_time_class(tmp_path: Path) -> None:
    code, log, bag = _run(tmp_path, 20)
    assert code == 0, log
    lines = [line for line in log.splitlines() if 'real-time set-up:' in line]
    assert len(lines) == 1 and 'SCHED_FIFO 20 for 2 loop threads' in lines[0], log
    assert 'MiB locked' in lines[0] and 'refused' not in log
    statuses = _statuses(bag, 'controller')
    assert statuses
    values = statuses[-1][2]
    assert values['realtime'].startswith('SCHED_FIFO 20 for ') and \
        values['realtime_refused'] == 'nothing'
    gaps = [float(v['longest_chain_gap_ms']) for _, _, v in statuses]
    running = [g for g in gaps if g > 0.0]  # 0 before the loop's first two samples
    assert len(running) >= 2 and 0.9 < min(running) and max(running) < 1000.0, gaps


@pytest.mark.skipif(os.getuid() != 0 or shutil.which('setpriv') is None,
                    reason='the test takes the rights away with setpriv, as root')
def test_a_refused_set_up_is_one_line_a_warn_and_the_run_goes_on(tmp_path: Path) -> None:
    code, log, bag = _run(tmp_path, 30, without_rights=True)
    assert code == 0, log
    refusals = [line for line in log.splitlines() if 'refused:' in line]
    assert len(refusals) == 3, log  # memory; the executor; the DDS receive thread
    assert any('locking memory refused' in line and 'RLIMIT_MEMLOCK 64 KiB' in line
               for line in refusals)
    executor = next(line for line in refusals if 'for the executor refused' in line)
    assert 'no CAP_SYS_NICE and RLIMIT_RTPRIO is 0 (< 30)' in executor
    assert LIMITS_FIX in executor and executor.endswith('running at normal priority')
    assert 'Traceback' not in log
    values = _statuses(bag, 'controller')[-1][2]
    assert values['realtime'].startswith('SCHED_OTHER for ')
    assert 'refused' in values['realtime_refused']
    armed = [s for s in _statuses(bag, 'controller') if s[2]['state'] == 'armed']
    assert armed and all(lv == 1 and msg.startswith('armed; ') and 'refused' in msg
                         for lv, msg, _ in armed), armed  # OK, but for the refusal
