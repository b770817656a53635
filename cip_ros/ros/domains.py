"""ROS domains held by one process, so that graphs on one machine never share one (ROS-free).

A lock-step graph on a domain shared with another run takes the other's samples for its
own, and every loop node then sees two publishers on its inputs and stops. A domain is
held with an advisory lock (``fcntl.flock``) on a file of its own in :data:`LOCKS`; the
test helpers, the pytest plugin (cip_ros.testing) and ``experiment``'s parallel runs all
take their domains here, so none of them takes another's.
"""

from __future__ import annotations

import fcntl
from pathlib import Path
import tempfile
from typing import IO

LOCKS = Path(tempfile.gettempdir()) / 'cip_ros_domains'
"""The lock files, one per domain (``<id>.lock``)."""
MAX_DOMAIN_ID = 101
"""The largest ROS_DOMAIN_ID ROS 2 recommends on Linux (higher ones may take ephemeral
ports; docs.ros.org, "The ROS_DOMAIN_ID")."""
_held: dict[int, IO[str]] = {}


class DomainClashError(RuntimeError):
    """No domain of the range is free, or another run's nodes are on the one given."""


def lock_domain(domain: int) -> IO[str] | None:
    """The open lock file of ``domain``, locked; None if another process holds it.

    The lock lasts until the file is closed (or the process ends).
    """
    LOCKS.mkdir(exist_ok=True)
    handle = (LOCKS / f'{domain}.lock').open('a')
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        return None
    return handle


def reserve_domain(first: int, count: int, start: int = 0) -> int:
    """A ROS_DOMAIN_ID in ``first`` .. ``first + count - 1`` that no other process holds.

    Held for the life of the process. A domain this process has not used yet comes first
    (from ``start`` on, in turn); when none is left, this process's own are used again.
    :class:`DomainClashError` names the range when every domain of it is another
    process's.
    """
    candidates = [first + (start + i) % count for i in range(count)]
    for domain in candidates:
        if domain in _held:
            continue
        handle = lock_domain(domain)
        if handle is not None:
            _held[domain] = handle
            return domain
    mine = [d for d in candidates if d in _held]
    if mine:
        return mine[0]
    raise DomainClashError(f'every ROS_DOMAIN_ID in {first}..{first + count - 1} is held by '
                           f'another process (lock files in {LOCKS}); end the other runs or '
                           f'give a range of your own')
