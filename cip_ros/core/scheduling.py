"""Real-time scheduling of a process's loop threads, and what the system granted (ROS-free).

The loop's work runs in a few threads: the executor's, the DDS receive threads of its
topics, the serial reader of a rig's device. On a busy machine they wait behind other
processes of the same class; a real-time class (``SCHED_FIFO``, or ``SCHED_RR``) at a
priority puts them ahead of all normal work, as ROS 2's own real-time demo
(ros2/demos pendulum_control) does. With it go locked memory (``mlockall``, so no page of
the process is paged out or faulted in on first touch while the loop runs), a heap
reserve faulted in up front and kept (glibc's ``mallopt``: no trimming, no separate
mappings), and optionally one CPU for the loop's threads.

:class:`LoopThreads` is a process's record: the set-up asks for it once
(:meth:`LoopThreads.set_up`); every thread on the loop's path joins it
(:meth:`LoopThreads.join` from the thread itself, or :meth:`LoopThreads.adopt` by its
id), and background threads that must never hold the loop up leave it
(:func:`normal_scheduling`). Where the system refuses (no ``CAP_SYS_NICE``,
``RLIMIT_RTPRIO`` too low, a cgroup without real-time runtime, ``RLIMIT_MEMLOCK`` too
low) the reason and its fix are one line in :attr:`LoopThreads.refusals`, the loop runs
on at normal priority, and nothing raises.
"""

from __future__ import annotations

from collections.abc import Callable
import ctypes
import ctypes.util
from dataclasses import dataclass, field
import os
from pathlib import Path
import resource
import threading

from cip_ros.core.errors import ConfigError

POLICIES = {'fifo': os.SCHED_FIFO, 'rr': os.SCHED_RR}
POLICY_NAMES = {os.SCHED_OTHER: 'SCHED_OTHER', os.SCHED_FIFO: 'SCHED_FIFO',
                os.SCHED_RR: 'SCHED_RR', os.SCHED_BATCH: 'SCHED_BATCH',
                os.SCHED_IDLE: 'SCHED_IDLE'}
MCL_CURRENT, MCL_FUTURE = 1, 2
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
"""glibc mallopt parameters (malloc.h)."""
HEAP_RESERVE_BYTES = 64 << 20
"""Heap faulted in and kept when memory is locked: allocations of the running loop come
from it instead of new mappings (each page of a new mapping faults on first touch)."""
CAP_SYS_NICE = 23
LIMITS_FIX = ("add '@realtime - rtprio 98' and '@realtime - memlock unlimited' to "
              '/etc/security/limits.d/realtime.conf, add yourself to the group realtime and '
              "log in again (or 'ulimit -r 98 -l unlimited' in a root shell before starting)")
"""How to grant the rights on a Debian or Ubuntu machine (docs/realtime.md)."""


@dataclass(frozen=True)
class RealtimeRequest:
    """What a process asks for its loop threads.

    Attributes
    ----------
    priority : int
        Real-time priority 1-98; 0: the set-up is off (normal scheduling).
    policy : str
        ``fifo`` (SCHED_FIFO) or ``rr`` (SCHED_RR).
    cpu : int
        The CPU the loop threads run on; -1: any.
    lock_memory : bool
        Lock the process's memory and fault in a heap reserve (with priority > 0).
    """

    priority: int = 0
    policy: str = 'fifo'
    cpu: int = -1
    lock_memory: bool = True

    @property
    def on(self) -> bool:
        """Whether a real-time class is asked for."""
        return self.priority > 0


@dataclass
class LoopThreads:
    """A process's loop threads, the scheduling they got, and what was refused."""

    request: RealtimeRequest = field(default_factory=RealtimeRequest)
    threads: dict[int, str] = field(default_factory=dict)
    """Native thread id -> what it is, for every thread that joined."""
    granted: dict[int, str] = field(default_factory=dict)
    """Native thread id -> the class and priority it runs at (``SCHED_FIFO 30``)."""
    refusals: list[str] = field(default_factory=list)
    """One line per refusal: what was refused, why, and the fix."""
    locked_bytes: int = 0
    """Resident memory locked when the memory was locked (0: not locked)."""
    report: Callable[[str], object] | None = None
    """Called with each refusal's line as it happens (the process's log)."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def set_up(self, request: RealtimeRequest) -> None:
        """Take ``request`` for the process: memory, then the calling thread.

        ConfigError when ``request.cpu`` is not a CPU this process may run on (bad input);
        a refusal of the system is recorded in :attr:`refusals`.
        """
        if request.cpu >= 0:
            allowed = os.sched_getaffinity(0)
            if request.cpu not in allowed:
                raise ConfigError(f'realtime.cpu = {request.cpu} is not a CPU this process '
                                  f'may run on ({_cpu_list(allowed)})')
        self.request = request
        if request.on and request.lock_memory:
            self._lock_memory()

    def join(self, what: str) -> str:
        """The calling thread is on the loop's path: give it the requested scheduling.

        Returns what it runs at (``SCHED_FIFO 30``, or its class when the set-up is off
        or was refused).
        """
        return self.adopt(threading.get_native_id(), what)

    def adopt(self, tid: int, what: str) -> str:
        """Thread ``tid`` of this process is on the loop's path (see :meth:`join`)."""
        request = self.request
        with self._lock:
            self.threads[tid] = what
            if request.on:
                try:
                    os.sched_setscheduler(tid, POLICIES[request.policy],
                                          os.sched_param(request.priority))
                except OSError as err:
                    self._refused(f'{POLICY_NAMES[POLICIES[request.policy]]} '
                                  f'{request.priority} for {what}', err, request.priority)
            if request.cpu >= 0:
                try:
                    os.sched_setaffinity(tid, {request.cpu})
                except OSError as err:
                    self._refused(f'CPU {request.cpu} for {what}', err, request.priority)
            granted = thread_scheduling(tid)
            self.granted[tid] = granted
        return granted

    def forget(self, tid: int) -> None:
        """Thread ``tid`` has ended (or left the loop's path)."""
        with self._lock:
            self.threads.pop(tid, None)
            self.granted.pop(tid, None)

    @property
    def real_time(self) -> bool:
        """Whether every thread that joined runs in a real-time class."""
        return bool(self.granted) and all(not g.startswith('SCHED_OTHER')
                                          for g in self.granted.values())

    def summary(self) -> str:
        """One line: what the loop threads got (for a log line and diagnostics)."""
        if not self.request.on and not self.real_time:
            return 'off (normal scheduling)'
        classes = sorted(set(self.granted.values())) or ['no loop thread yet']
        memory = f'{self.locked_bytes / 2**20:.0f} MiB locked' if self.locked_bytes else \
            'memory not locked'
        cpu = f'CPU {self.request.cpu}' if self.request.cpu >= 0 else 'any CPU'
        return f'{", ".join(classes)} for {len(self.granted)} loop threads, {memory}, {cpu}'

    def _refused(self, what: str, err: OSError, priority: int) -> None:
        self._note(f'{what} refused: {refusal_reason(err, priority)}')

    def _note(self, line: str) -> None:
        if line not in self.refusals:
            self.refusals.append(line)
            if self.report is not None:
                self.report(line)

    def _lock_memory(self) -> None:
        libc = _libc()
        if libc is None:
            self._note('locking memory refused: no C library to call mlockall in')
            return
        libc.mallopt(M_TRIM_THRESHOLD, -1)  # freed heap stays with the process
        libc.mallopt(M_MMAP_MAX, 0)  # large blocks from the heap, not new mappings
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            errno = ctypes.get_errno()
            soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
            limit = 'unlimited' if soft == resource.RLIM_INFINITY else f'{soft >> 10} KiB'
            self._note(f'locking memory refused: {os.strerror(errno)} (RLIMIT_MEMLOCK {limit}, '
                       f'the process holds {resident_bytes() >> 20} MiB); {LIMITS_FIX}')
            return
        reserve = ctypes.create_string_buffer(HEAP_RESERVE_BYTES)  # zeroed: every page
        del reserve  # touched; freed into the heap, which keeps it
        self.locked_bytes = resident_bytes()


def normal_scheduling() -> None:
    """Run the calling thread in the normal class (a background thread of the loop's).

    A thread inherits its creator's class: one started by a real-time loop thread (a
    bag's committer, a writer) would otherwise run ahead of the loop it serves.
    """
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def real_time_allowed() -> bool:
    """Whether this process may put a thread in SCHED_FIFO (tried on the calling thread)."""
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        return False
    os.sched_setscheduler(0, before[0], before[1])
    return True


def thread_scheduling(tid: int = 0) -> str:
    """The class and priority of thread ``tid`` (0: the calling one): ``SCHED_FIFO 30``."""
    policy = os.sched_getscheduler(tid)
    name = POLICY_NAMES.get(policy, str(policy))
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        return f'{name} {os.sched_getparam(tid).sched_priority}'
    return name


def refusal_reason(err: OSError, priority: int) -> str:
    """Why the system refused a real-time class at ``priority``, and the fix, in one line."""
    if err.errno != 1:  # EPERM is the refusal; anything else is named as it is
        return os.strerror(err.errno or 0) if err.errno else str(err)
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if not has_capability(CAP_SYS_NICE) and soft != resource.RLIM_INFINITY \
            and soft < priority:
        return (f'no CAP_SYS_NICE and RLIMIT_RTPRIO is {soft} (< {priority}); {LIMITS_FIX}; '
                f'running at normal priority')
    runtime = _rt_runtime_us()
    if runtime is not None:
        return (f"this process's control group has no real-time runtime ({runtime}: "
                f'cpu.rt_runtime_us is 0; give it some, or run outside the container or '
                f'cgroup); running at normal priority')
    return f'{os.strerror(err.errno)}; {LIMITS_FIX}; running at normal priority'


def has_capability(bit: int) -> bool:
    """Whether the process's effective capabilities hold capability ``bit``."""
    try:
        for line in Path('/proc/self/status').read_text().splitlines():
            if line.startswith('CapEff:'):
                return bool(int(line.split()[1], 16) >> bit & 1)
    except OSError:
        pass
    return False


def resident_bytes() -> int:
    """The process's resident memory now (bytes)."""
    try:
        pages = int(Path('/proc/self/statm').read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return 0
    return pages * os.sysconf('SC_PAGE_SIZE')


def thread_names() -> dict[int, str]:
    """Native id -> name of every thread of this process (Linux's ``comm``)."""
    names = {}
    for task in Path('/proc/self/task').iterdir():
        try:
            names[int(task.name)] = (task / 'comm').read_text().strip()
        except (OSError, ValueError):
            continue  # a thread that ended meanwhile
    return names


def _rt_runtime_us() -> str | None:
    """The cgroup file that gives this process no real-time runtime, if one does (v1)."""
    try:
        for line in Path('/proc/self/cgroup').read_text().splitlines():
            _, controllers, path = line.split(':', 2)
            if 'cpu' in controllers.split(','):
                name = controllers.split(',')[0] if controllers else 'cpu'
                runtime = Path('/sys/fs/cgroup') / name / path.lstrip('/') / 'cpu.rt_runtime_us'
                if runtime.is_file() and runtime.read_text().strip() == '0':
                    return str(runtime)
    except (OSError, ValueError):
        pass
    return None


def _cpu_list(cpus: set[int]) -> str:
    return 'CPUs ' + ', '.join(str(c) for c in sorted(cpus))


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library('c')
    return ctypes.CDLL(name, use_errno=True) if name else None


LOOP_THREADS = LoopThreads()
"""This process's."""
