"""Real-time scheduling of the loop threads: what is granted, and what a refusal says.

Each case runs in a child process of its own: a locked memory or a real-time class must
not stay with the test process. A refusal is made as the system makes it for a user
without the rights: the child drops root (so CAP_SYS_NICE and CAP_IPC_LOCK with it) and
lowers RLIMIT_RTPRIO and RLIMIT_MEMLOCK.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from cip_ros.core.errors import ConfigError
from cip_ros.core.scheduling import (
    LoopThreads,
    real_time_allowed,
    RealtimeRequest,
    thread_scheduling,
)

NOBODY = 65534
CHILD = textwrap.dedent("""
    import json, os, resource, sys, threading
    from cip_ros.core.scheduling import LoopThreads, RealtimeRequest, normal_scheduling, \\
        thread_scheduling
    spec = json.loads(sys.argv[1])
    if spec.get('drop_rights'):
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 << 10, 64 << 10))
        if os.getuid() == 0:
            os.setgid(65534)
            os.setuid(65534)
    threads = LoopThreads()
    reported = []
    threads.report = reported.append
    threads.set_up(RealtimeRequest(**spec['request']))
    main = threads.join('the executor')
    seen = {}
    def background():
        seen['inherited'] = thread_scheduling()
        normal_scheduling()
        seen['left'] = thread_scheduling()
    t = threading.Thread(target=background)
    t.start(); t.join()
    print(json.dumps({'main': main, 'real_time': threads.real_time, **seen,
                      'refusals': threads.refusals, 'reported': reported,
                      'locked': threads.locked_bytes, 'summary': threads.summary(),
                      'affinity': sorted(os.sched_getaffinity(0))}))
""")


def _child(request: dict[str, object], drop_rights: bool = False) -> dict[str, object]:
    out = subprocess.run([sys.executable, '-c', CHILD,
                          json.dumps({'request': request, 'drop_rights': drop_rights})],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result: dict[str, object] = json.loads(out.stdout)
    return result


REAL_TIME = pytest.mark.skipif(not real_time_allowed(),
                               reason='this machine refuses SCHED_FIFO to the tests '
                                      '(no CAP_SYS_NICE, RLIMIT_RTPRIO 0)')


def test_off_leaves_the_thread_as_it_is() -> None:
    result = _child({'priority': 0})
    assert result['main'] == 'SCHED_OTHER'
    assert result['refusals'] == [] and result['locked'] == 0
    assert result['summary'] == 'off (normal scheduling)'


@REAL_TIME
def test_the_loop_thread_gets_the_class_and_background_threads_leave_it() -> None:
    result = _child({'priority': 20, 'policy': 'rr', 'lock_memory': False})
    assert result['main'] == 'SCHED_RR 20' and result['real_time'] is True
    assert result['inherited'] == 'SCHED_RR 20'  # a thread it starts inherits the class
    assert result['left'] == 'SCHED_OTHER'
    assert result['refusals'] == []
    assert 'SCHED_RR 20 for 1 loop threads, memory not locked, any CPU' in str(result['summary'])


@REAL_TIME
def test_memory_is_locked_with_a_heap_reserve() -> None:
    result = _child({'priority': 10})
    assert result['main'] == 'SCHED_FIFO 10'
    assert isinstance(result['locked'], int) and result['locked'] > 64 << 20  # the reserve


@REAL_TIME
def test_the_loop_thread_runs_on_its_cpu_and_the_process_keeps_the_others() -> None:
    cpu = max(os.sched_getaffinity(0))
    result = _child({'priority': 10, 'cpu': cpu, 'lock_memory': False})
    assert f'CPU {cpu}' in str(result['summary'])
    assert result['affinity'] == [cpu]  # the joining thread is the process's main thread


@pytest.mark.skipif(os.getuid() != 0 and real_time_allowed(),
                    reason='the tests can neither drop root nor lack the rights')
def test_a_refusal_says_why_and_how_to_fix_it_and_the_loop_runs_on() -> None:
    result = _child({'priority': 30}, drop_rights=True)
    assert result['main'] == 'SCHED_OTHER' and result['real_time'] is False
    refusals = result['refusals']
    assert isinstance(refusals, list) and len(refusals) == 2, refusals
    memory, scheduling = refusals
    assert memory.startswith('locking memory refused: ')
    assert 'RLIMIT_MEMLOCK 64 KiB' in memory and 'memlock unlimited' in memory
    assert scheduling.startswith('SCHED_FIFO 30 for the executor refused: no CAP_SYS_NICE '
                                 'and RLIMIT_RTPRIO is 0 (< 30)')
    assert '/etc/security/limits.d/realtime.conf' in scheduling
    assert scheduling.endswith('running at normal priority')
    assert result['reported'] == refusals  # each logged as it happened


def test_a_cpu_the_process_may_not_use_is_named() -> None:
    allowed = os.sched_getaffinity(0)
    with pytest.raises(ConfigError, match=r'realtime.cpu = 1023 is not a CPU this process '
                                          r'may run on \(CPUs 0'):
        LoopThreads().set_up(RealtimeRequest(priority=0, cpu=1023))
    assert os.sched_getaffinity(0) == allowed


def test_the_calling_threads_class_is_read() -> None:
    assert thread_scheduling() in ('SCHED_OTHER', 'SCHED_BATCH', 'SCHED_IDLE') or \
        thread_scheduling().startswith(('SCHED_FIFO ', 'SCHED_RR '))


def test_asking_whether_real_time_is_allowed_changes_nothing() -> None:
    before = thread_scheduling()
    allowed = real_time_allowed()
    assert thread_scheduling() == before
    assert allowed is (os.getuid() == 0 or allowed)  # root may; others as their limits say
