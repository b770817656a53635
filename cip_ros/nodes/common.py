"""What every cip_ros node shares: QoS, validated parameters, logging, spinning.

Parameters come from the core's configuration specs, so each limit is written once
(cip_ros.core.config). The set-parameters callback is registered before anything is
declared, so ``--params-file`` and ``-p`` overrides are checked the same way as
runtime changes; a rejected runtime change keeps the old value running. Parameters a
node cannot apply while it runs (the sample rate, the hardware) are read-only after
start, so a change is refused with a reason rather than accepted and ignored.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
import gc
import logging
import os
import sys
import time
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
import rclpy
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.executors import ExternalShutdownException
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.impl.rcutils_logger import RcutilsLogger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from cip_ros.core.config import check_value, Config, from_flat, parameter_specs, ParameterSpec
from cip_ros.core.errors import CipError, ConfigError
from cip_ros.nodes.transport import transport_chosen

# Loop publishers keep 1000 samples (1 s) so a reliable recorder that falls behind
# or loses packets for a while still gets every message retransmitted (the fault tests
# saw other processes' subscribers get none of a process's samples for 0.5 and 0.8 s
# after a peer was SIGKILLed, while that process ran on); loop subscribers keep only
# the newest sample, so a consumer that falls behind acts on the latest one. The
# publishers are TRANSIENT_LOCAL so that a recorder whose subscription the publisher
# side discovers a few ms late still receives those samples from the history (volatile
# loop subscribers ask for no history and never see an old sample).
LOOP_PUBLISHER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                history=HistoryPolicy.KEEP_LAST, depth=1000,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
LOOP_SUBSCRIBER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                 history=HistoryPolicy.KEEP_LAST, depth=1,
                                 durability=DurabilityPolicy.VOLATILE)
RECORDER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                          history=HistoryPolicy.KEEP_LAST, depth=2000,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_RECORDER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                      history=HistoryPolicy.KEEP_LAST, depth=100,
                                      durability=DurabilityPolicy.VOLATILE)

STEADY_CLOCK = Clock(clock_type=ClockType.STEADY_TIME)
"""The steady clock of the timers that are never reset (diagnostics, watchdog looks)."""


def resettable_timer_clock() -> Clock:
    """A steady clock of its own, for one timer that its node resets.

    rclpy's EventsExecutor manages the timers of each clock together, and a reset
    re-evaluates them all: a timer of that clock that is due then is dispatched twice,
    the second time early, after which it skips its next period (measured: with a 1 ms
    timer reset on every tick, 11-16 of 100 calls of each 10 Hz timer on the same clock
    came twice and then a period late; none on a clock of their own). A node's
    diagnostics report would go missing that way. A timer that is reset therefore
    gets a clock that no other timer uses.
    """
    return Clock(clock_type=ClockType.STEADY_TIME)


SPIN_WAIT_S = 0.1
"""Longest single wait of a node process's executor before it checks for shutdown (s)."""


def spec(name: str, default: Any, units: str, description: str, *,
         low: float | None = None, high: float | None = None, low_open: bool = False,
         high_open: bool = False, choices: tuple[str, ...] | None = None) -> ParameterSpec:
    """A node-local parameter spec (not part of the core Config)."""
    return ParameterSpec(name, default, units, description, low, high, low_open, high_open,
                         choices, None)


def _descriptor(s: ParameterSpec, read_only: bool = False) -> ParameterDescriptor:
    limits = []
    if s.low is not None:
        limits.append(f'{">" if s.low_open else ">="} {s.low:g}')
    if s.high is not None:
        limits.append(f'{"<" if s.high_open else "<="} {s.high:g}')
    if s.choices:
        limits.append('one of ' + ', '.join(s.choices))
    if s.length:
        limits.append(f'{s.length} entries')
    if read_only:
        limits.append('read-only at runtime')
    units = f' [{s.units}]' if s.units else ''
    d = ParameterDescriptor(name=s.name, description=f'{s.description}{units}',
                            additional_constraints='; '.join(limits), read_only=read_only,
                            dynamic_typing=s.choices is None and not isinstance(s.default,
                                                                                 (bool, str)))
    if s.low is not None and s.high is not None and s.length is None:
        d.floating_point_range = [FloatingPointRange(from_value=float(s.low),
                                                     to_value=float(s.high), step=0.0)]
    return d


def _ros_default(value: Any) -> Any:
    if isinstance(value, tuple):
        return [float(v) for v in value]
    return value


def _check_local(s: ParameterSpec, value: Any) -> Any:
    if isinstance(s.default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f'{s.name} = {value!r} must be true or false')
        return value
    if isinstance(s.default, int) and s.choices is None:
        number = check_value(s, value)
        if number != int(number):
            raise ConfigError(f'{s.name} = {value!r} must be a whole number')
        return int(number)
    if isinstance(s.default, str) and s.choices is None:
        if not isinstance(value, str):
            raise ConfigError(f'{s.name} = {value!r} must be a string')
        return value
    return check_value(s, value)


class NodeParameters:
    """Declares and validates a node's parameters; keeps the current Config.

    Parameters
    ----------
    node : Node
    sections : sequence of str
        Core configuration sections the node uses ('top', 'controller', 'model', ...).
    local : sequence of ParameterSpec
        Parameters of this node only; their values are in ``values``.
    check : callable, optional
        Extra check of a candidate (Config, values); raise CipError to reject.
    on_change : callable, optional
        Called with the new (Config, values) after an accepted runtime change.
    computed : sequence of (name, default)
        Parameters the node publishes (gains); outside changes are rejected.
    read_only : iterable of str, or True
        Parameters that cannot change after start (True: all of them); a runtime change
        is refused by rclpy with the reason "read-only".
    """

    def __init__(self, node: Node, sections: Sequence[str], local: Sequence[ParameterSpec] = (),
                 check: Callable[[Config, dict[str, Any]], None] | None = None,
                 on_change: Callable[[Config, dict[str, Any]], None] | None = None,
                 computed: Iterable[tuple[str, Any]] = (),
                 read_only: Iterable[str] | bool = ()) -> None:
        self._node = node
        self._core = {s.name: s for s in parameter_specs(*sections)}
        self._local = {s.name: s for s in local}
        self._check = check
        self._on_change = on_change
        self._computed = dict(computed)
        self._internal = False
        self._declaring = True
        self.config = Config()
        self.values: dict[str, Any] = {s.name: s.default for s in local}
        fixed = (set(self._core) | set(self._local) if read_only is True
                 else set(read_only or ()))
        node.add_on_set_parameters_callback(self._validate)
        try:
            for s in [*self._core.values(), *self._local.values()]:
                node.declare_parameter(s.name, _ros_default(s.default),
                                       _descriptor(s, s.name in fixed))
            for name, default in self._computed.items():
                node.declare_parameter(name, default, ParameterDescriptor(
                    name=name, description='computed by the node; read it, do not set it'))
        except (InvalidParameterValueException, InvalidParameterTypeException,
                ParameterException) as err:
            raise ConfigError(f'node {node.get_name()}: {err}') from err
        self._declaring = False
        if self._check is not None:
            try:
                self._check(self.config, self.values)
            except CipError as err:
                raise ConfigError(f'node {node.get_name()}: {err}') from err
        node.add_post_set_parameters_callback(self._applied)

    def _candidate(self, params: Sequence[Parameter[Any]]) -> tuple[Config, dict[str, Any]]:
        core: dict[str, Any] = {}
        values = dict(self.values)
        for p in params:
            if p.name in self._core:
                core[p.name] = p.value
            elif p.name in self._local:
                values[p.name] = _check_local(self._local[p.name], p.value)
        return from_flat(core, self.config), values

    def _validate(self, params: list[Parameter[Any]]) -> SetParametersResult:
        if not self._declaring and not self._internal and any(
                p.name in self._computed for p in params):
            names = [p.name for p in params if p.name in self._computed]
            return SetParametersResult(successful=False,
                                       reason=f'{", ".join(names)} are computed by the node')
        try:
            config, values = self._candidate(params)
            if not self._declaring and self._check is not None:
                self._check(config, values)
        except CipError as err:
            self._node.get_logger().warning(f'rejected parameter change: {err}')
            return SetParametersResult(successful=False, reason=str(err))
        self.config, self.values = config, values
        return SetParametersResult(successful=True)

    def _applied(self, params: list[Parameter[Any]]) -> None:
        if self._internal or self._on_change is None:
            return
        if any(p.name in self._core or p.name in self._local for p in params):
            self._on_change(self.config, self.values)

    def publish_computed(self, values: dict[str, Any]) -> None:
        """Set the node's computed parameters (for example the designed gains)."""
        self._internal = True
        try:
            self._node.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        finally:
            self._internal = False


class ThrottledLog:
    """Warnings (or errors) from the per-sample path, at most one per key and period.

    rclpy's own ``throttle_duration_sec`` inspects the caller's frame on every call, even
    a suppressed one: about 150 us here, far too much at 1 kHz. This checks one steady
    clock reading and formats nothing unless the message goes out; the line then says
    how many like it were held back.
    """

    def __init__(self, node: Node, period_s: float = 1.0) -> None:
        self._logger = node.get_logger()
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self.rejected = 0
        """Messages passed to :meth:`reject` (a node's ``rejected_messages``)."""

    def reject(self, what: str, err: Exception) -> None:
        """Count a rejected input message and warn ``rejected <what>: <err>``, throttled."""
        self.rejected += 1
        self.warning(what, lambda: f'rejected {what}: {err}')

    def _ready(self, key: str) -> int | None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return None
        self._last[key] = now
        return self._held.pop(key, 0)

    @staticmethod
    def _text(text: str | Callable[[], str], held: int) -> str:
        message = text() if callable(text) else text
        return f'{message} (+{held} more since the last report)' if held else message

    def warning(self, key: str, text: str | Callable[[], str]) -> None:
        """Log ``text`` (a string or a function making it) unless ``key`` spoke recently."""
        held = self._ready(key)
        if held is not None:
            self._logger.warning(self._text(text, held))

    def error(self, key: str, text: str | Callable[[], str]) -> None:
        """As ``warning``, at error level."""
        held = self._ready(key)
        if held is not None:
            self._logger.error(self._text(text, held))


class _RclpyHandler(logging.Handler):
    def __init__(self, node: Node) -> None:
        super().__init__()
        self._logger = node.get_logger()

    def emit(self, record: logging.LogRecord) -> None:
        log_at(self._logger, record.levelno, self.format(record))


def log_at(logger: RcutilsLogger, level: int, message: str) -> None:
    """Log ``message`` to an rclpy logger at a ``logging`` level."""
    if level >= logging.ERROR:
        logger.error(message)
    elif level >= logging.WARNING:
        logger.warning(message)
    elif level >= logging.INFO:
        logger.info(message)
    else:
        logger.debug(message)


def route_core_logging(node: Node) -> None:
    """Send the core's ``logging`` records to this node's rclpy logger."""
    core = logging.getLogger('cip_ros.core')
    if not any(isinstance(h, _RclpyHandler) for h in core.handlers):
        core.addHandler(_RclpyHandler(node))
        core.setLevel(logging.INFO)
        core.propagate = False


def uses_sim_time(node: Node) -> bool:
    """True when the node runs on /clock (lock-step): its samples cannot go stale."""
    return node.get_parameter('use_sim_time').value is True


def ns_to_s(ns: int) -> float:
    """Nanoseconds to seconds."""
    return ns * 1e-9


def spin_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
               until: Callable[[Sequence[Node]], Future[bool] | None] | None = None, *,
               fresh_process: bool = False) -> int:
    """Create nodes, spin them on one EventsExecutor, shut down cleanly.

    Returns the process exit code: 0; 1 when a node could not start (the reason,
    with the parameter, value and limit, is printed); 2 when ``until`` completed with
    False (the run failed, for example a lock-step loop that stalled).
    ``fresh_process``: an executable's own first ROS context, so that the Fast DDS
    transport can be chosen in full (cip_ros.nodes.transport).
    """
    with transport_chosen(os.environ, fresh_process) as (level, transport):
        rclpy.init(args=args)
        log_at(rclpy.logging.get_logger('cip_ros.transport'), level, transport)
        return _spin(factories, until)


def _spin(factories: Sequence[Callable[[], Node]],
          until: Callable[[Sequence[Node]], Future[bool] | None] | None) -> int:
    nodes: list[Node] = []
    code = 0
    try:
        for factory in factories:
            nodes.append(factory())
        # Everything made so far lives as long as the process: out of the collector with
        # it. A full collection of the ~130,000 objects numpy, scipy and control bring
        # takes about 45 ms here, a pause the 1 kHz loop would feel; frozen, about 0.05 ms.
        gc.collect()
        gc.freeze()
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        future = until(nodes) if until is not None else None
        future = future if future is not None else Future[bool]()
        # With a timeout: the EventsExecutor's spin() and untimed spin_until_future_complete
        # poll, keeping a quarter of a core busy on an idle node; timed waits sleep. The
        # timeout was cut from 0.5 s when stalls of 0.49, 1.0 and 2.0 s after a peer was
        # killed looked like multiples of it; they were not this wait but sends blocked
        # in Fast DDS's shared memory (cip_ros.nodes.transport).
        while rclpy.ok() and not future.done():
            executor.spin_until_future_complete(future, timeout_sec=SPIN_WAIT_S)
        if future.done() and future.result() is False:
            code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # A signal can shut the context down while the EventsExecutor waits; it then
        # raises a bare RuntimeError. A clean stop all the same; anything else is not.
        if rclpy.ok():
            raise
    except CipError as err:
        print(f'[FATAL] {err}', file=sys.stderr)
        code = 1
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
