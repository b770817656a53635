"""Starting, spinning and stopping the nodes of one process.

``spin_nodes`` is every executable's main loop: it checks the parameter files named on
the command line (one line naming the file and the problem, instead of rcl's traceback),
gives the nodes the namespace ``/cip`` unless ``-r __ns:=...`` says otherwise, spins them
on one EventsExecutor, and stops them cleanly on SIGINT or SIGTERM. Its own signal
handlers only ask the loop to stop: a callback is never interrupted, and a second signal
while the nodes close (a recorder writing its bag's metadata) is ignored.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
import faulthandler
import gc
import os
from pathlib import Path
import signal
import sys
import threading
from types import FrameType

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from cip_ros.core.config import NODES, read_yaml
from cip_ros.core.errors import CipError, ConfigError
from cip_ros.nodes.logs import log_at
from cip_ros.nodes.transport import transport_chosen

DEFAULT_NAMESPACE = '/cip'
SPIN_WAIT_S = 0.1
"""Longest single wait of the executor before the loop looks for a stop request (s).

With a timeout, the EventsExecutor sleeps; its ``spin()`` and an untimed
``spin_until_future_complete`` poll and keep a quarter of a core busy on an idle node."""

SHUTDOWN_LIMIT_S = 10.0
"""How long an executable's nodes may take to be destroyed after the loop stopped (s).

Fast DDS can deadlock while a participant is destroyed as its peers leave (a loop process
stopped together with the others): the main thread spins in
``DomainParticipant::set_listener`` (eProsima/Fast-DDS#6513), holding the interpreter
lock, on a discovery callback that waits for a lock. No signal ends such a process but
SIGKILL. Past the limit, faulthandler (its own thread, no interpreter lock needed) prints
every thread's traceback and ends the process with exit code 1. Bags are closed well
within it.
"""

EXIT_OK, EXIT_CONFIG, EXIT_RUN_FAILED = 0, 1, 2
"""Exit codes: a clean stop; a node could not start (bad parameter or file); the run
failed (``until`` completed with False, e.g. a lock-step loop that stalled)."""


def ros_arguments(args: Sequence[str]) -> list[str]:
    """The ``--ros-args`` part of a command line (without the markers)."""
    out: list[str] = []
    inside = False
    for arg in args:
        if arg == '--ros-args':
            inside = True
        elif arg == '--':
            inside = False
        elif inside:
            out.append(arg)
    return out


def with_default_namespace(args: Sequence[str], namespace: str = DEFAULT_NAMESPACE) -> list[str]:
    """``args`` plus ``-r __ns:=namespace`` unless they remap the namespace already."""
    ros = ros_arguments(args)
    remapped = any(a.startswith('__ns:=') or ':__ns:=' in a for a in ros)
    if remapped:
        return list(args)
    return [*args, '--ros-args', '-r', f'__ns:={namespace}']


def check_parameter_files(args: Sequence[str]) -> list[str]:
    """Validate every ``--params-file`` of ``args`` as rcl will read it.

    Returns warnings (blocks that name no cip_ros node); raises ConfigError naming the file
    and the problem for a file rcl would refuse.
    """
    ros = ros_arguments(args)
    files = [ros[i + 1] for i, a in enumerate(ros[:-1]) if a == '--params-file']
    warnings = []
    for name in files:
        document = read_yaml(Path(name), 'parameters file')
        if not isinstance(document, dict):
            raise ConfigError(f'parameters file {name} must map node names to blocks with '
                              f'ros__parameters, not {type(document).__name__}')
        for key, block in document.items():
            if not isinstance(block, dict) or not isinstance(block.get('ros__parameters'),
                                                             dict):
                raise ConfigError(f'parameters file {name}: block {key!r} needs a '
                                  f'ros__parameters mapping')
            node = str(key).rstrip('/').rsplit('/', 1)[-1]
            if '*' not in str(key) and node not in NODES:
                warnings.append(f'parameters file {name}: block {key!r} names no cip_ros node '
                                f'({", ".join(NODES)}); its parameters are ignored')
    return warnings


class StopRequest:
    """SIGINT/SIGTERM handlers that ask the spin loop to stop, nothing more."""

    def __init__(self) -> None:
        self.requested = False
        self.signals = 0

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        """The handler: note the request (a second signal changes nothing more)."""
        self.signals += 1
        self.requested = True

    @contextlib.contextmanager
    def installed(self, keep: bool = False) -> Iterator[StopRequest]:
        """Install the handlers in the main thread for the block.

        They are restored after it unless ``keep``: an executable keeps them to its end,
        so a signal that comes while it exits is one more request to stop, not a kill.
        """
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        saved = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            if not keep:
                for s, handler in saved.items():
                    signal.signal(s, handler)


def take_flag(argv: list[str], flag: str) -> bool:
    """Whether ``flag`` stands before ``--ros-args`` in ``argv``; it is removed from there."""
    ros_start = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    if flag not in argv[:ros_start]:
        return False
    argv.remove(flag)
    return True


def spin_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
               until: Callable[[Sequence[Node]], Future[bool] | None] | None = None, *,
               fresh_process: bool = False, namespace: str = DEFAULT_NAMESPACE) -> int:
    """Create nodes, spin them on one EventsExecutor, stop cleanly; the exit code.

    0: a clean stop; 1: a node could not start (the reason, with the parameter, value and
    limit, or the file and its problem, is printed in one line); 2: ``until`` completed
    with False (the run failed). ``fresh_process``: an executable's own first ROS
    context, so that the Fast DDS transport can be chosen in full
    (cip_ros.nodes.transport).
    """
    argv = with_default_namespace(list(sys.argv if args is None else args), namespace)
    try:
        for warning in check_parameter_files(argv):
            print(f'[WARN] {warning}', file=sys.stderr)
    except ConfigError as err:
        print(f'[FATAL] {err}', file=sys.stderr)
        return EXIT_CONFIG
    stop = StopRequest()
    with transport_chosen(os.environ, fresh_process) as (level, transport), \
            stop.installed(keep=fresh_process):
        try:
            rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as err:  # rcl refuses the command line (RCLError)
            print(f'[FATAL] cannot start: {str(err).splitlines()[0]}', file=sys.stderr)
            return EXIT_CONFIG
        log_at(rclpy.logging.get_logger('cip_ros.transport'), level, transport)
        return _spin(factories, until, stop, SHUTDOWN_LIMIT_S if fresh_process else None)


def _spin(factories: Sequence[Callable[[], Node]],
          until: Callable[[Sequence[Node]], Future[bool] | None] | None,
          stop: StopRequest, shutdown_limit_s: float | None) -> int:
    nodes: list[Node] = []
    code = EXIT_OK
    try:
        for factory in factories:
            nodes.append(factory())
        # Everything made so far lives as long as the process: out of the collector with
        # it. A full collection of the ~130,000 objects numpy, scipy and control bring
        # takes about 45 ms, a pause the 1 kHz loop would feel; frozen, about 0.05 ms.
        gc.collect()
        gc.freeze()
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        future = until(nodes) if until is not None else None
        future = future if future is not None else Future[bool]()
        while rclpy.ok() and not future.done() and not stop.requested:
            executor.spin_until_future_complete(future, timeout_sec=SPIN_WAIT_S)
        if future.done() and future.result() is False:
            code = EXIT_RUN_FAILED
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except CipError as err:
        print(f'[FATAL] {err}', file=sys.stderr)
        code = EXIT_CONFIG
    finally:
        if shutdown_limit_s is not None:  # an executable's own process: see SHUTDOWN_LIMIT_S
            faulthandler.dump_traceback_later(shutdown_limit_s, exit=True)
        try:
            for node in nodes:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            if shutdown_limit_s is not None:
                faulthandler.cancel_dump_traceback_later()
        gc.unfreeze()
    return code
