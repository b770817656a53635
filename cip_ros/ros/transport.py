"""Fast DDS transports of a cip_ros process: UDP only, never shared memory.

Set in the process's environment before ``rclpy.init``. In Fast DDS's shared-memory
transport each port is guarded by interprocess mutexes that are not robust, and a send
waits 1 s on one (2 s in one path) before it gives up (eProsima/Fast-DDS#1144,
eProsima/Fast-DDS#5469). A peer process killed while it holds one leaves it held, and
every later send to that peer, in whichever thread publishes, waits that long: the loop
stops for a second after a peer is SIGKILLed, and a rig's cart runs on at its last rate
meanwhile. Over UDP a dead peer costs a send nothing.

- By default ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, unless the environment sets it.
- ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (or a value rcl does not know, which it
  takes for LOCALHOST) makes rmw_fastrtps replace the transports with its own, shared
  memory included, whatever ``FASTDDS_BUILTIN_TRANSPORTS`` says. For it a node process
  instead runs localhost-only discovery from a Fast DDS profile
  (``fastdds_loopback_udp.xml``) over UDP bound to loopback; the range is then left to
  that profile (``SYSTEM_DEFAULT``). Peers that use shared memory (ROS tools with
  ``LOCALHOST``) talk to it over UDP.
- Where the environment already chose (a profile file of its own, static peers, or
  another builtin transport), it is left as it is, with a warning under ``LOCALHOST``.
  ``LOCALHOST`` is also left to rmw_fastrtps (logged) for nodes run inside a larger
  program, whose first participant may have come before them (Fast DDS reads a
  profile file only then).
- Another RMW implementation is left alone.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, MutableMapping
import contextlib
import logging
from pathlib import Path

from cip_ros.core.environ import restored

FASTDDS_TRANSPORTS = 'UDPv4'
"""``FASTDDS_BUILTIN_TRANSPORTS`` of a cip_ros process unless the environment sets it."""

LOOPBACK_UDP_PROFILE = Path(__file__).with_name('fastdds_loopback_udp.xml')
"""Fast DDS profile for ``LOCALHOST`` discovery without shared memory."""

CWD_PROFILE = 'DEFAULT_FASTDDS_PROFILES.xml'
"""The profile file Fast DDS loads from the working directory when no file is named."""

_KNOWN_RANGES = ('', 'OFF', 'SUBNET', 'SYSTEM_DEFAULT')
_TRANSPORT_VARIABLES = ('FASTDDS_BUILTIN_TRANSPORTS', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                        'FASTDDS_DEFAULT_PROFILES_FILE')


def localhost_discovery(environ: Mapping[str, str]) -> bool:
    """Whether rcl takes ``ROS_AUTOMATIC_DISCOVERY_RANGE`` for LOCALHOST.

    As rcl does: LOCALHOST itself, and any value it does not know (it warns, "assuming
    localhost only"); unset or empty is SUBNET.
    """
    return environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '') not in _KNOWN_RANGES


def choose_transport(environ: MutableMapping[str, str],
                     fresh_process: bool = True) -> tuple[int, str]:
    """Set the Fast DDS transport variables in ``environ``; (logging level, what was done).

    ``fresh_process``: nothing in this process has made a Fast DDS participant yet. Fast
    DDS reads its profile file only when the first one is made, so the loopback profile
    can be chosen only then; in a larger program (tests, an application composing the
    nodes with others) ``LOCALHOST`` is left to rmw_fastrtps.
    """
    rmw = environ.get('RMW_IMPLEMENTATION', '')
    if rmw and not rmw.startswith('rmw_fastrtps'):
        return logging.DEBUG, f'RMW_IMPLEMENTATION={rmw}: its transports are left to it'
    builtin = environ.get('FASTDDS_BUILTIN_TRANSPORTS')
    if not localhost_discovery(environ):
        if builtin is not None:
            return logging.DEBUG, f'Fast DDS transports: FASTDDS_BUILTIN_TRANSPORTS={builtin}'
        environ['FASTDDS_BUILTIN_TRANSPORTS'] = FASTDDS_TRANSPORTS
        return logging.DEBUG, f'Fast DDS transports: {FASTDDS_TRANSPORTS} only'
    given = environ['ROS_AUTOMATIC_DISCOVERY_RANGE']
    if not fresh_process:
        return logging.INFO, (
            f'ROS_AUTOMATIC_DISCOVERY_RANGE={given} in a process with other ROS '
            'participants: transports left to rmw_fastrtps, shared memory included (Fast '
            "DDS takes a profile file only at a process's first participant)")
    chosen = []
    profiles = environ.get('FASTDDS_DEFAULT_PROFILES_FILE')
    if profiles and profiles != str(LOOPBACK_UDP_PROFILE):
        chosen.append(f'FASTDDS_DEFAULT_PROFILES_FILE={profiles}')
    elif not profiles and Path(CWD_PROFILE).is_file():
        chosen.append(f'{CWD_PROFILE} in the working directory')
    if environ.get('ROS_STATIC_PEERS'):
        chosen.append(f'ROS_STATIC_PEERS={environ["ROS_STATIC_PEERS"]}')
    if builtin not in (None, FASTDDS_TRANSPORTS):
        chosen.append(f'FASTDDS_BUILTIN_TRANSPORTS={builtin}')
    if not LOOPBACK_UDP_PROFILE.is_file():
        chosen.append(f'{LOOPBACK_UDP_PROFILE} missing (an incomplete install)')
    if chosen:
        return logging.WARNING, (
            f'ROS_AUTOMATIC_DISCOVERY_RANGE={given} with {", ".join(chosen)}: transports '
            'left to rmw_fastrtps, which adds shared memory for LOCALHOST; a peer process '
            'that dies holding a shared-memory port lock then stalls every send of this '
            'process to it for 1-2 s (README "Transport")')
    environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
    environ['FASTDDS_DEFAULT_PROFILES_FILE'] = str(LOOPBACK_UDP_PROFILE)
    return logging.INFO, (
        f'ROS_AUTOMATIC_DISCOVERY_RANGE={given}: localhost-only discovery over loopback '
        f'UDP from {LOOPBACK_UDP_PROFILE.name}, without the shared memory rmw_fastrtps '
        'would add')


@contextlib.contextmanager
def transport_chosen(environ: MutableMapping[str, str],
                     fresh_process: bool = True) -> Iterator[tuple[int, str]]:
    """``choose_transport`` for the life of a ROS context; ``environ`` is restored after.

    rcl and Fast DDS read these variables when the context and its participant are
    made, so the context keeps what was chosen, and the variables of a larger program
    running the nodes are as they were. (What Fast DDS took from a profile file at a
    process's first participant stays for the process.)
    """
    with restored(environ, _TRANSPORT_VARIABLES):
        yield choose_transport(environ, fresh_process)
