"""Clocks of the nodes' timers.

rclpy's EventsExecutor manages the timers of each clock together (it warns once a clock
has eight or more) and a reset re-evaluates them all: a timer of that clock that is due
then is dispatched twice, the second time early, after which it skips its next period,
so a node's diagnostics report would go missing. So each node keeps its never-reset
timers on a steady clock of its own (``CipNode.timer_clock``), and a timer that its node
resets gets a clock no other timer uses. The timers manager is rclpy's
``src/rclpy/events_executor/timers_manager.cpp`` (ros2/rclpy#1391); ros2/rclcpp#2889 is
the same family of bug in rclcpp's EventsExecutor.
"""

from __future__ import annotations

from rclpy.clock import Clock
from rclpy.clock_type import ClockType


def resettable_timer_clock() -> Clock:
    """A steady clock of its own, for one timer that its node resets."""
    return Clock(clock_type=ClockType.STEADY_TIME)
