"""Fast DDS transports of a cip_ros process: UDP only, never shared memory.

Set in the process's environment before ``rclpy.init``. In Fast DDS's shared-memory
transport each port is guarded by interprocess mutexes that are not robust, and a send
waits 1 s on one (2 s in one path) before it gives up. A peer process killed while it
holds one leaves it held, and every later send to that peer, in whichever thread
publishes, waits that long. The fault tests, which ran with shared memory until this
was found, saw the rig process stop for 1 s, and once for 1 s then 2 s, right after a
peer was SIGKILLed, in 3 of about 90 kills; a rig's cart would have run on at its last
rate meanwhile. Over UDP a dead peer costs a send nothing.

- By default ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, unless the environment sets it.
- ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` makes rmw_fastrtps replace the
  transports with its own, shared memory included, whatever
  ``FASTDDS_BUILTIN_TRANSPORTS`` says. For it the process instead runs the same
  localhost-only discovery from a Fast DDS profile (``fastdds_loopback_udp.xml``) over
  loopback UDP; the range is then left to that profile (``SYSTEM_DEFAULT``). Peers
  that use shared memory (ROS tools with ``LOCALHOST``) talk to it over UDP.
- Where the environment already chose (a profile file of its own, static peers, or
  another builtin transport), it is left as it is, with a warning under ``LOCALHOST``.
- Another RMW implementation is left alone.
"""

from __future__ import annotations

from collections.abc import Iterator, MutableMapping
import contextlib
import logging
from pathlib import Path

FASTDDS_TRANSPORTS = 'UDPv4'
"""``FASTDDS_BUILTIN_TRANSPORTS`` of a cip_ros process unless the environment sets it."""

LOOPBACK_UDP_PROFILE = Path(__file__).with_name('fastdds_loopback_udp.xml')
"""Fast DDS profile for ``LOCALHOST`` discovery without shared memory."""

_CHOICES = ('FASTDDS_DEFAULT_PROFILES_FILE', 'ROS_STATIC_PEERS')
_SET = ('FASTDDS_BUILTIN_TRANSPORTS', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
        'FASTDDS_DEFAULT_PROFILES_FILE')


def choose_transport(environ: MutableMapping[str, str]) -> tuple[int, str]:
    """Set the Fast DDS transport variables in ``environ``; (logging level, what was done)."""
    rmw = environ.get('RMW_IMPLEMENTATION', '')
    if rmw and not rmw.startswith('rmw_fastrtps'):
        return logging.DEBUG, f'RMW_IMPLEMENTATION={rmw}: its transports are left to it'
    builtin = environ.get('FASTDDS_BUILTIN_TRANSPORTS')
    if environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        if builtin is not None:
            return logging.DEBUG, f'Fast DDS transports: FASTDDS_BUILTIN_TRANSPORTS={builtin}'
        environ['FASTDDS_BUILTIN_TRANSPORTS'] = FASTDDS_TRANSPORTS
        return logging.DEBUG, f'Fast DDS transports: {FASTDDS_TRANSPORTS} only'
    chosen = [f'{name}={environ[name]}' for name in _CHOICES if environ.get(name)]
    if builtin not in (None, FASTDDS_TRANSPORTS):
        chosen.append(f'FASTDDS_BUILTIN_TRANSPORTS={builtin}')
    if not LOOPBACK_UDP_PROFILE.is_file():
        chosen.append(f'{LOOPBACK_UDP_PROFILE} missing (an incomplete install)')
    if chosen:
        return logging.WARNING, (
            f'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST with {", ".join(chosen)}: transports '
            'left to rmw_fastrtps, which adds shared memory for LOCALHOST; a peer process '
            'that dies holding a shared-memory port lock then stalls every send of this '
            'process to it for 1-2 s (README "Transport")')
    environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
    environ['FASTDDS_DEFAULT_PROFILES_FILE'] = str(LOOPBACK_UDP_PROFILE)
    # Fast DDS reads its profile file once per process; should this process have made a
    # participant before, its builtin transports are UDP all the same.
    environ['FASTDDS_BUILTIN_TRANSPORTS'] = FASTDDS_TRANSPORTS
    return logging.INFO, (
        'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST: localhost-only discovery over loopback '
        f'UDP from {LOOPBACK_UDP_PROFILE.name}, without the shared memory rmw_fastrtps '
        'would add')


@contextlib.contextmanager
def transport_chosen(environ: MutableMapping[str, str]) -> Iterator[tuple[int, str]]:
    """``choose_transport`` for the life of a ROS context; ``environ`` is restored after.

    Fast DDS and rcl read these variables when the context and its participants are
    made, so restoring them changes nothing for it, and nodes run inside a larger
    program (tests, an application composing them) leave its environment as it was.
    """
    saved = {name: environ.get(name) for name in _SET}
    try:
        yield choose_transport(environ)
    finally:
        for name, value in saved.items():
            if value is None:
                environ.pop(name, None)
            else:
                environ[name] = value
