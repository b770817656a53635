"""Starting, spinning and stopping the nodes of one process.

``spin_nodes`` is every executable's main loop: it checks the parameter files named on
the command line and gives the nodes their namespace (cip_ros.ros.command_line), spins
them on one EventsExecutor, and stops them on SIGINT or SIGTERM in every phase:

- while it starts (files read, rcl initialised, nodes made), a signal ends the start-up
  at once;
- while the nodes spin, a signal asks the loop to stop: the executor is woken at once,
  even when its queue never empties (a lock-step loop), and the nodes are destroyed
  (the rig disarmed first, the bag closed);
- in an executable's own process, the first signal also gives the stop
  ``STOP_LIMIT_S`` to finish, and a second signal ends the process at once (the
  default action): a recording left that way is completed by ``repair``. Such a
  process ends as soon as its nodes are destroyed (:func:`end_process`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
import ctypes
import faulthandler
import gc
import os
import signal
import sys
import threading
from types import FrameType
from typing import NoReturn

import rclpy
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from cip_ros.core.errors import CipError, ConfigError
from cip_ros.core.scheduling import LOOP_THREADS
from cip_ros.ros.command_line import (
    CheckedParameterFiles,
    DEFAULT_NAMESPACE,
    ros_arguments,
    take_flag,
    with_default_namespace,
)
from cip_ros.ros.logs import log_at
from cip_ros.ros.realtime import set_up as set_up_realtime
from cip_ros.ros.transport import transport_chosen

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

STOP_LIMIT_S = 1.0
"""After SIGINT or SIGTERM, how long an executable may take to end (s); past it, as past
``SHUTDOWN_LIMIT_S``, faulthandler ends the process (exit code 1, a bag left to
``repair``). A clean stop takes a few hundred ms."""

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

EXIT_OK, EXIT_CONFIG, EXIT_RUN_FAILED = 0, 1, 2
"""Exit codes: a clean stop (the scenario's end, or a signal); a node could not start
(bad parameter or file); the run failed (``until`` completed with False, e.g. a
lock-step loop that stalled)."""


class StartInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM while the process starts: the start-up ends at once."""


class StopRequest:
    """SIGINT/SIGTERM handlers of one process's nodes, by phase (see the module).

    ``own_process``: an executable's own process, whose second signal ends it at once
    and whose stop is limited to ``STOP_LIMIT_S``.
    """

    def __init__(self, own_process: bool = False) -> None:
        self.own_process = own_process
        self.requested = False
        self.signals = 0
        self.starting = True
        self._executor: Executor | None = None
        self._wake: Future[None] | None = None

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        """The handler: note the request; end a start-up; wake a spinning executor."""
        self.signals += 1
        self.requested = True
        if self.own_process:
            for s in STOP_SIGNALS:  # the next signal ends the process at once
                signal.signal(s, signal.SIG_DFL)
            faulthandler.dump_traceback_later(STOP_LIMIT_S, exit=True)
        if self.starting:
            raise StartInterrupted(signum)
        if self._executor is not None:
            # A handler runs between two bytecodes of whatever the main thread runs,
            # possibly inside a Future's lock; the task sets the future from the loop.
            self._executor.create_task(self._woken)

    def _woken(self) -> None:
        if self._wake is not None and not self._wake.done():
            self._wake.set_result(None)

    def spinning(self, executor: Executor, wake: Future[None]) -> None:
        """The start-up is over: a signal now wakes ``executor`` by completing ``wake``."""
        self._executor, self._wake = executor, wake
        self.starting = False

    @contextlib.contextmanager
    def installed(self, keep: bool = False) -> Iterator[StopRequest]:
        """Install the handlers in the main thread for the block.

        They are restored after it unless ``keep``: an executable keeps them to its end,
        so a signal that comes while it exits is handled as any other.
        """
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        saved = {s: signal.signal(s, self) for s in STOP_SIGNALS}
        try:
            yield self
        finally:
            if not keep:
                for s, handler in saved.items():
                    signal.signal(s, handler)


def spin_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
               until: Callable[[Sequence[Node]], Future[bool] | None] | None = None, *,
               fresh_process: bool = False, namespace: str = DEFAULT_NAMESPACE) -> int:
    """Create nodes, spin them on one EventsExecutor, stop cleanly; the exit code.

    0: a clean stop; 1: a node could not start (the reason, with the parameter, value and
    limit, or the file and its problem, is printed in one line); 2: ``until`` completed
    with False (the run failed). ``fresh_process``: an executable's own first ROS
    context, so that the Fast DDS transport can be chosen in full
    (cip_ros.ros.transport).
    """
    argv = with_default_namespace(list(sys.argv if args is None else args), namespace)
    stop = StopRequest(own_process=fresh_process)
    with stop.installed(keep=fresh_process):
        try:
            files = CheckedParameterFiles(argv)
        except ConfigError as err:
            print(f'[FATAL] {err}', file=sys.stderr)
            return EXIT_CONFIG
        except StartInterrupted:
            return EXIT_OK
        for warning in files.warnings:
            print(f'[WARN] {warning}', file=sys.stderr)
        try:
            with transport_chosen(os.environ, fresh_process) as (level, transport):
                try:
                    rclpy.init(args=files.argv, signal_handler_options=SignalHandlerOptions.NO)
                except StartInterrupted:
                    raise
                except Exception as err:  # rcl refuses the command line (RCLError)
                    reason = files.original_names(str(err).splitlines()[0])
                    if type(err).__name__ == 'UnknownROSArgsError':  # its text: a list
                        reason = f'unknown ROS arguments {reason} (known: -p, -r, ' \
                                 f'--params-file, --log-level, --enclave...)'
                    print(f'[FATAL] cannot start: {reason}', file=sys.stderr)
                    return EXIT_CONFIG
                finally:
                    files.remove()
                log_at(rclpy.logging.get_logger('cip_ros.transport'), level, transport)
                code = _spin(factories, until, stop,
                             SHUTDOWN_LIMIT_S if fresh_process else None)
        except StartInterrupted:
            rclpy.try_shutdown()
            code = EXIT_OK
    if fresh_process:
        end_process(code)
    return code


def end_process(code: int) -> NoReturn:
    """End an executable's own process now that its nodes are gone (files closed).

    The interpreter's own finalisation (modules, the frozen objects of numpy and scipy)
    takes up to a second on a loaded machine and does nothing a stopped graph needs, so
    the process flushes its output and exits without it.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)  # the C stdio buffers rcutils may have filled
    os._exit(code)


def _real_time(nodes: Sequence[Node]) -> None:
    """The nodes' real-time set-up, before the executor (whose threads then inherit it)."""
    logger = rclpy.logging.get_logger('cip_ros.realtime')
    LOOP_THREADS.report = logger.warning
    line = set_up_realtime(nodes)
    if line is not None:
        logger.info(line)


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
        _real_time(nodes)
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        future = until(nodes) if until is not None else None
        future = future if future is not None else Future[bool]()
        # The EventsExecutor checks its timeout only when its queue is empty
        # (EventsQueue::RunUntil in rclpy's events_executor/events_queue.cpp); a
        # lock-step loop never empties it, so the loop is woken through this future.
        wake = Future[None]()

        def woken(_: Future[bool]) -> None:
            if not wake.done():
                wake.set_result(None)
        future.add_done_callback(woken)
        stop.spinning(executor, wake)
        while rclpy.ok() and not future.done() and not stop.requested:
            executor.spin_until_future_complete(wake, timeout_sec=SPIN_WAIT_S)
        if future.done() and future.result() is False:
            code = EXIT_RUN_FAILED
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except CipError as err:
        print(f'[FATAL] {err}', file=sys.stderr)
        code = EXIT_CONFIG
    finally:
        stop.starting = False  # a signal from here on only counts
        # An executable's own process: see SHUTDOWN_LIMIT_S; after a signal its own
        # STOP_LIMIT_S runs already.
        if shutdown_limit_s is not None and not stop.requested:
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


__all__ = ['DEFAULT_NAMESPACE', 'end_process', 'EXIT_CONFIG', 'EXIT_OK', 'EXIT_RUN_FAILED',
           'ros_arguments', 'SHUTDOWN_LIMIT_S', 'spin_nodes', 'STOP_LIMIT_S', 'StopRequest',
           'take_flag']
