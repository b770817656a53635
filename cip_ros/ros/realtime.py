"""The real-time set-up of a process of loop nodes, applied before its loop starts.

``spin_nodes`` calls :func:`set_up` once the process's nodes exist and before the
executor is made: the nodes have read ``realtime.*`` (cip_ros.core.config.RealtimeConfig)
with their other parameters, so the set-up takes effect only after they are validated.
With ``realtime.priority`` > 0:

- the memory is locked and a heap reserve faulted in (``realtime.lock_memory``);
- the calling thread, which becomes the executor's, runs in the real-time class; so do
  the threads it starts from now on, the executor's own among them, unless they leave
  it (cip_ros.core.scheduling.normal_scheduling: a bag's committer does);
- Fast DDS's receive threads of the loop's data (``dds.udp.<port>``, its user-data ports
  by the RTPS port rule) are moved to the same class; its discovery, event and logging
  threads were made before and stay in the normal class;
- a rig's serial reader thread joins when the port opens (cip_ros.device.link);
- with ``realtime.cpu`` >= 0, all of these run on that CPU.

A process whose nodes are not in the loop (the recorder alone) keeps normal scheduling.
What the system refuses is logged in one line with its fix; the nodes' /diagnostics then
say WARN, and the loop runs on at normal priority. Every loop node reports what its
process got (:func:`status_values`).
"""

from __future__ import annotations

from collections.abc import Sequence
import re
from typing import Any

from rclpy.node import Node

from cip_ros.core.config import Config
from cip_ros.core.health import Health
from cip_ros.core.scheduling import LOOP_THREADS, LoopThreads, RealtimeRequest, thread_names

PORT_BASE, DOMAIN_GAIN, PARTICIPANT_GAIN = 7400, 250, 2
"""The RTPS well-known port rule Fast DDS follows (DDSI-RTPS 2.5, 9.6.1.1)."""
USER_OFFSETS = (1, 11)
"""Port offsets of user data: multicast (d2) and unicast (d3, plus 2 per participant);
the even offsets (d0, d1) carry discovery."""
DDS_RECEIVE = re.compile(r'dds\.(udp|shm)\.(\d+)$')


def request_of(config: Config) -> RealtimeRequest:
    """The set-up ``config`` asks for."""
    r = config.realtime
    return RealtimeRequest(priority=r.priority, policy=r.policy, cpu=r.cpu,
                           lock_memory=r.lock_memory)


def user_data_port(port: int, domain: int) -> bool:
    """Whether RTPS port ``port`` of ``domain`` carries user data (not discovery)."""
    offset = port - PORT_BASE - DOMAIN_GAIN * domain
    if not 0 <= offset < DOMAIN_GAIN:
        return False
    return offset == USER_OFFSETS[0] or (offset >= USER_OFFSETS[1]
                                         and (offset - USER_OFFSETS[1]) % PARTICIPANT_GAIN == 0)


def dds_receive_threads(domain: int, names: dict[int, str] | None = None) -> dict[int, str]:
    """Native id -> name of the Fast DDS threads that receive the loop's data."""
    found = {}
    for tid, name in (names if names is not None else thread_names()).items():
        match = DDS_RECEIVE.match(name)
        if match and user_data_port(int(match.group(2)), domain):
            found[tid] = name
    return found


def set_up(nodes: Sequence[Node], loop_threads: LoopThreads = LOOP_THREADS) -> str | None:
    """Apply the nodes' real-time set-up to this process; the log line, or None if off.

    ConfigError when the nodes ask for different set-ups, or for a CPU the process may
    not use.
    """
    loop = [n for n in nodes if getattr(n, 'CHAIN_PLACE', 0) and hasattr(n, 'params')]
    requests = {request_of(n.params.config) for n in loop}
    if not requests:
        return None
    if len(requests) > 1:
        from cip_ros.core.errors import ConfigError
        raise ConfigError('the nodes of one process were given different realtime.* '
                          f'values ({", ".join(sorted(map(_text, requests)))}); the process '
                          'has one set-up: give them all the same')
    request = requests.pop()
    if not request.on and request.cpu < 0:
        loop_threads.join('the executor')  # recorded, so diagnostics say what it runs at
        return None
    loop_threads.set_up(request)
    loop_threads.join('the executor')
    domain = nodes[0].context.get_domain_id()
    for tid, name in dds_receive_threads(domain).items():
        loop_threads.adopt(tid, f'Fast DDS {name}')
    return f'real-time set-up: {loop_threads.summary()}'


def status_values(loop_threads: LoopThreads = LOOP_THREADS) -> list[tuple[str, Any]]:
    """What the process's loop threads got, for a node's /diagnostics."""
    return [('realtime', loop_threads.summary()),
            ('realtime_refused', '; '.join(loop_threads.refusals) or 'nothing')]


def degraded(level: Health, message: str,
             loop_threads: LoopThreads = LOOP_THREADS) -> tuple[Health, str]:
    """A node's level and message, WARN when its process's real-time set-up was refused."""
    if loop_threads.refusals and level == Health.OK:
        return Health.WARN, f'{message}; {loop_threads.refusals[0]}'
    return level, message


def _text(request: RealtimeRequest) -> str:
    return (f'priority {request.priority} {request.policy}, cpu {request.cpu}, lock_memory '
            f'{str(request.lock_memory).lower()}')
