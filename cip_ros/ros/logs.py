"""Logging of the nodes: throttled per-sample warnings and the core's records."""

from __future__ import annotations

from collections.abc import Callable
import logging
import threading
import time

from rclpy.impl.rcutils_logger import RcutilsLogger
from rclpy.node import Node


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

    def info(self, key: str, text: str | Callable[[], str]) -> None:
        """Log ``text`` at info level unless ``key`` spoke within the period."""
        held = self._ready(key)
        if held is not None:
            self._logger.info(self._text(text, held))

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


_RUNNING = threading.local()
"""The node whose callback runs in this thread (``node``), if any."""


def callback_of(node: Node) -> Node | None:
    """Note that a callback of ``node`` runs in this thread; the node noted before."""
    previous: Node | None = getattr(_RUNNING, 'node', None)
    _RUNNING.node = node
    return previous


def callback_done(previous: Node | None) -> None:
    """The callback noted by :func:`callback_of` returned: note ``previous`` again."""
    _RUNNING.node = previous


class _RclpyHandler(logging.Handler):
    """Logs a core record under the node whose callback made it (else the first node)."""

    def __init__(self, node: Node) -> None:
        super().__init__()
        self._fallback = node

    def emit(self, record: logging.LogRecord) -> None:
        node = getattr(_RUNNING, 'node', None) or self._fallback
        log_at(node.get_logger(), record.levelno, self.format(record))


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
    """Send the ROS-free packages' ``logging`` records to the nodes' rclpy loggers.

    A record goes to the node whose guarded callback made it (cip_ros.ros.base), so a
    bag's failure is logged under the recorder even in a composed graph; records made
    outside any callback (start-up, another thread) go to the process's first node.
    """
    for name in ('cip_ros.core', 'cip_ros.sim', 'cip_ros.device', 'cip_ros.bags'):
        logger = logging.getLogger(name)
        if not any(isinstance(h, _RclpyHandler) for h in logger.handlers):
            logger.addHandler(_RclpyHandler(node))
            logger.setLevel(logging.INFO)
            logger.propagate = False


class RateLimit:
    """At most ``rate_hz`` events per second, with bursts of ``burst`` (a token bucket).

    An input topic that anyone can publish to (a push) takes no more than its share of
    the executor: messages beyond the rate are counted and dropped before any work.
    """

    def __init__(self, rate_hz: float, burst: int) -> None:
        self._per_ns = rate_hz * 1e-9
        self._burst = float(burst)
        self._tokens = float(burst)
        self._last_ns = time.monotonic_ns()
        self.allowed = 0
        self.dropped = 0

    def allow(self) -> bool:
        """Whether one more event fits now (both outcomes are counted)."""
        now = time.monotonic_ns()
        self._tokens = min(self._burst, self._tokens + (now - self._last_ns) * self._per_ns)
        self._last_ns = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            self.allowed += 1
            return True
        self.dropped += 1
        return False
