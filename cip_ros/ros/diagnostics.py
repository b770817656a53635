"""The /diagnostics status of a cip_ros node: loop counters, latency, one slow timer.

Per sample a node only counts (``LoopMonitor.output``: an addition and a clock read, plus
one on the wall clock in real time); everything else happens in the status timer, every
``diagnostics_period_s`` (1 s by default) and at once when the node's safety state
changes (a trip, a watchdog stop, a fault). Statuses are named ``<node>: <task>`` as
diagnostic_updater names them, with a ``hardware_id`` (``none`` for pure software). Each
carries, besides the node's own keys:

``loop_rate_hz``
    Outputs per second over the last period (steady clock).
``latency_median_ms``, ``latency_max_ms``
    Wall-clock time from the input's stamp (the encoder sample) to the output, over the
    last period; ``n/a`` in lock-step, where stamps are simulated time.
``input_age_ms``
    Time since the node's last output (steady clock); a node whose input has stopped
    turns WARN after ``safety.max_input_age_s`` (0.1 s by default) and STALE after a
    whole period.
``period_s``
    Length of the window the figures above cover.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import math
import time
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.publisher import Publisher

from cip_ros.core.health import Health, HealthReport
from cip_ros.core.stats import percentile
from cip_ros.graph.wire import diagnostic_array_cdr

LATENCY_BUFFER = 2048
"""Latencies a window holds before its buffer grows (a 1 s window at 1 kHz is 1000)."""
NodeStatus = tuple[Health, str, Sequence[tuple[str, Any]]]
"""What a node reports: level, one-line summary, its own key-value pairs."""


def format_value(value: Any) -> str:
    """A diagnostics value as text: booleans as true/false, floats to 6 digits."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.6g}'
    return str(value)


class LoopMonitor:
    """Counts a node's outputs and, on a wall clock, their latency from the input stamp."""

    def __init__(self, wall_clock: bool) -> None:
        self.wall_clock = wall_clock
        self.outputs = 0
        self.last_output_ns: int | None = None
        # An array, not a list: the report's median is then one partition, a few
        # microseconds instead of the conversion of a thousand Python ints.
        self._latencies_ns = np.empty(LATENCY_BUFFER, dtype=np.int64)
        self._latency_count = 0
        self._window_outputs = 0
        self._window_start_ns = time.monotonic_ns()

    def output(self, stamp_ns: int) -> None:
        """One output derived from the input stamped ``stamp_ns``."""
        self.outputs += 1
        self.last_output_ns = time.monotonic_ns()
        if self.wall_clock:
            n = self._latency_count
            if n == len(self._latencies_ns):  # a window longer than the buffer: grow it
                self._latencies_ns = np.concatenate((self._latencies_ns,
                                                     np.empty_like(self._latencies_ns)))
            self._latencies_ns[n] = time.time_ns() - stamp_ns
            self._latency_count = n + 1

    def input_age_s(self) -> float:
        """Time since the last output (s, steady clock); infinite before the first."""
        last = self.last_output_ns
        return math.inf if last is None else (time.monotonic_ns() - last) * 1e-9

    def window(self) -> list[tuple[str, Any]]:
        """Rate and latency since the last call, then start a new window."""
        now = time.monotonic_ns()
        period_s = max((now - self._window_start_ns) * 1e-9, 1e-9)
        rate = (self.outputs - self._window_outputs) / period_s
        latencies = self._latencies_ns[:self._latency_count]
        self._latency_count = 0
        self._window_outputs = self.outputs
        self._window_start_ns = now
        if not self.wall_clock:
            median: Any = 'n/a'
            worst: Any = 'n/a'
        elif latencies.size:
            median = percentile(latencies, 50.0) * 1e-6
            worst = int(latencies.max()) * 1e-6
        else:
            median = worst = math.nan
        age = self.input_age_s()
        return [('loop_rate_hz', rate), ('latency_median_ms', median),
                ('latency_max_ms', worst), ('input_age_ms', age * 1e3 if math.isfinite(age)
                                            else 'inf'), ('period_s', period_s)]


def input_health(monitor: LoopMonitor, warn_after_s: float, stale_after_s: float,
                 what: str) -> NodeStatus | None:
    """WARN or STALE when a node's input stopped; None while it flows (or never came)."""
    age = monitor.input_age_s()
    if not math.isfinite(age) or age <= warn_after_s:
        return None
    level = Health.STALE if age > stale_after_s else Health.WARN
    return level, f'no {what} for {age:.3f} s', ()


class NodeDiagnostics:
    """Publishes one node's status on /diagnostics every period and on demand.

    Parameters
    ----------
    node : Node
    task : str
        What the node does, the second half of the status name ``<node>: <task>``.
    hardware_id : str
        The device the status is about (``none`` for pure software).
    monitor : LoopMonitor
        The node's output counter.
    collect : callable
        Returns the node's (level, message, own key-value pairs).
    publisher : Publisher
        The node's publisher of /diagnostics.
    now_ns : callable
        The time a report is stamped with: the run's clock (simulated time in lock-step,
        for every node alike, the wall clock in real time).

    The node calls :meth:`publish` from its status timer and on safety events.
    """

    def __init__(self, node: Node, task: str, hardware_id: str, monitor: LoopMonitor,
                 collect: Callable[[], NodeStatus], publisher: Publisher[Any],
                 now_ns: Callable[[], int]) -> None:
        self.name = f'{node.get_name()}: {task}'
        self.hardware_id = hardware_id
        self._monitor = monitor
        self._collect = collect
        self._pub = publisher
        self._now_ns = now_ns
        self.last: HealthReport | None = None

    def report(self) -> HealthReport:
        """The node's status now (starts a new rate and latency window)."""
        level, message, own = self._collect()
        values = [*self._monitor.window(), *own]
        return HealthReport(self.name, level, message, self.hardware_id,
                            tuple((k, format_value(v)) for k, v in values))

    def publish(self) -> None:
        """Publish the status now."""
        self.last = self.report()
        self._pub.publish(diagnostic_array_cdr(self._now_ns(), [self.last]))
