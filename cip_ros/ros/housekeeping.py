"""Periodic housekeeping waits for the quiet part of the loop's millisecond.

At 1 kHz the executor thread is busy for the first half of each millisecond, from the
encoder sample through estimate and control to the stepper command, and idle after it.
A status report costs a few hundred microseconds (a DiagnosticArray built and
published); run by its timer whenever it falls due, it lands inside that chain at a
fixed phase to the loop (a 1 s timer against a 1 ms loop) and makes every later hop of
the same sample wait, once a second, every second.

So a periodic job that falls due while samples flow is held, and run right after the
end of a sample's chain in this process: after the node with the highest place in the
loop (``CipNode.CHAIN_PLACE``: encoder_driver 1 up to the plant or the rig bridge 5,
which takes the stepper command) has done its output. One held job per sample, the
oldest first. In a composed graph (sim_graph, rig_graph) the chain ends at the plant
or the bridge; a node alone in its process ends its own part of it. When no chain has
ended for ``LOOP_GONE_S`` (nothing runs, or the loop has stopped), and for a job held
longer than ``LONGEST_HOLD_S``, nothing waits. Reports on a safety event
(``CipNode.publish_status``) are never held.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
import time
from typing import Any

LOOP_GONE_S = 0.005
"""No chain has ended for this long: the loop is not running, a job runs at once."""
LONGEST_HOLD_S = 0.05
"""A held job runs at the latest this long after it fell due."""
GAP_WINDOW_NS = 1_000_000_000
"""The window of :meth:`Housekeeping.longest_gap_ns` (steady clock)."""


class Housekeeping:
    """The held jobs of one process and the place of the node that ends its chain."""

    def __init__(self, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self._clock_ns = clock_ns
        self._places: dict[int, int] = {}  # id(node) -> its place in the chain
        self.chain_end = 0
        """The highest place of a registered node (0: no loop node in this process)."""
        self._held: deque[tuple[int, object, Callable[[], None]]] = deque()
        self._last_end_ns = -1 << 62
        self.held_total = 0
        """Jobs that waited for a chain's end (for tests and profiles)."""
        self._gap_ns = self._previous_gap_ns = 0
        self._window_start_ns = clock_ns()

    def register(self, node: object, place: int) -> None:
        """A loop node of this process at ``place`` in the chain (1 = first)."""
        self._places[id(node)] = place
        self.chain_end = max(self._places.values())

    def unregister(self, node: object) -> None:
        """The node is gone; its held jobs are dropped."""
        self._places.pop(id(node), None)
        self.chain_end = max(self._places.values(), default=0)
        self.cancel(node)

    def run_or_hold(self, node: object, job: Callable[[], None]) -> None:
        """Run ``job`` (a node's guarded timer callback) now, or after the next chain's end.

        A job still held when its timer comes again is not held twice.
        """
        now = self._clock_ns()
        self._run_overdue(now)
        if now - self._last_end_ns > LOOP_GONE_S * 1e9:
            job()
            return
        if not any(j is job for _, _, j in self._held):
            self._held.append((now, node, job))
            self.held_total += 1

    def cancel(self, node: object) -> None:
        """Drop the held jobs of ``node``."""
        self._held = deque(h for h in self._held if h[1] is not node)

    def chain_done(self, place: int) -> None:
        """A node at ``place`` has done its output: at the chain's end, run one held job."""
        if place != self.chain_end:
            return
        now = self._clock_ns()
        if now - self._window_start_ns >= GAP_WINDOW_NS:
            self._previous_gap_ns, self._gap_ns = self._gap_ns, 0
            self._window_start_ns = now
        if self._last_end_ns > -1 << 61:  # not the first chain
            self._gap_ns = max(self._gap_ns, now - self._last_end_ns)
        self._last_end_ns = now
        if self._held:
            self._held.popleft()[2]()
            self._run_overdue(now)

    def _run_overdue(self, now: int) -> None:
        while self._held and now - self._held[0][0] > LONGEST_HOLD_S * 1e9:
            self._held.popleft()[2]()

    def longest_gap_ns(self) -> int:
        """The longest time between two chain ends over the last one to two windows (ns).

        The loop's worst pause as this process saw it: one sample period while the loop
        keeps pace, more where the process waited (a busy machine, a page fault, a
        collection). 0 before two chains have ended.
        """
        return max(self._gap_ns, self._previous_gap_ns)

    @property
    def held(self) -> int:
        """Jobs waiting now."""
        return len(self._held)


HOUSEKEEPING = Housekeeping()
"""This process's (one executor per process, as spin_nodes runs it)."""


def held_job(node: Any, job: Callable[[], None]) -> Callable[[], None]:
    """A timer callback that runs ``job`` through this process's housekeeping."""
    def run() -> None:
        HOUSEKEEPING.run_or_hold(node, job)
    return run
