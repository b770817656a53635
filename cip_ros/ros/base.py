"""The one shape of a cip_ros node: parameters first, guarded callbacks, a safe state.

A node file holds one ``CipNode`` subclass. Its ``__init__`` calls ``declare_config`` (the
node's parameters from the one configuration, validated before they take effect), then
makes its publishers, subscriptions and timers with ``subscribe``, ``every`` and
``serve``. Work happens in those callbacks, one call into the ROS-free core each.

Every callback made that way is guarded: an exception in it (a bug, never a user error:
inputs are validated before use) is caught at the node's boundary, logged with its
traceback once, reported as ERROR on /diagnostics, and puts the node in its safe state
(``enter_safe_state``: the controller stops commanding, the stepper driver stops the
cart, ...). The process, and with it the other nodes of a composed graph, runs on.

Time: ``mode`` decides. In ``lockstep`` a loop node runs on the simulation's /clock
(``use_sim_time`` is set for it) and its wall-clock checks are off, since the loop waits
for every sample. In ``realtime`` the wall-clock safety checks are on, and a loop node
refuses ``use_sim_time:=true``: on a rig nothing may switch them off.
"""

from __future__ import annotations

from collections.abc import Callable
import importlib
import inspect
import os
import time
import traceback
from typing import Any, ClassVar, TypeVar

from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.service import Service
from rclpy.subscription import Subscription
from rclpy.timer import Timer

from cip_ros.core.config import Config
from cip_ros.core.errors import ConfigError
from cip_ros.core.health import Health
from cip_ros.core.safety import check_not_future, check_sample_age, SinglePublisher
from cip_ros.graph.interfaces import INTERFACES
from cip_ros.graph.topics import DIAGNOSTICS, Topic
from cip_ros.graph.topics import Service as GraphService
from cip_ros.ros.clocks import resettable_timer_clock
from cip_ros.ros.diagnostics import LoopMonitor, NodeDiagnostics, NodeStatus
from cip_ros.ros.housekeeping import held_job, HOUSEKEEPING
from cip_ros.ros.logs import callback_done, callback_of, route_core_logging, ThrottledLog
from cip_ros.ros.parameters import NodeParameters
from cip_ros.ros.qos import PROFILES
from cip_ros.ros.realtime import degraded, status_values
from cip_ros.sim.pacing import CLOCK_PERIOD_NS

Prepared = TypeVar('Prepared')
PUBLISHER_CHECK_PERIOD_S = 0.1
"""How often a node counts the publishers of its single-publisher inputs (s)."""
PROFILE = os.environ.get('CIP_ROS_PROFILE', '') not in ('', '0')
"""With CIP_ROS_PROFILE=1 every guarded callback's CPU time is counted (benchmarks/
profile_loop.py prints the table); off, the guards cost nothing more."""
NO_ARGUMENTS = inspect.Signature()
CALLBACK_CPU: dict[tuple[str, str], list[int]] = {}
"""(node, callback) -> [calls, thread CPU ns], filled when PROFILE is on."""


def _profiled(node: str, name: str, callback: Callable[..., Any],
              timer: bool = False) -> Callable[..., Any]:
    """``callback`` with its calls and thread CPU time counted in CALLBACK_CPU.

    A timer's wrapper takes no argument: the executor would pass a TimerInfo to one that
    takes any.
    """
    entry = CALLBACK_CPU.setdefault((node, name), [0, 0])
    clock = time.thread_time_ns

    def timed(msg: Any) -> Any:
        start = clock()
        try:
            return callback(msg)
        finally:
            entry[0] += 1
            entry[1] += clock() - start

    def timed_timer() -> Any:
        start = clock()
        try:
            return callback()
        finally:
            entry[0] += 1
            entry[1] += clock() - start
    return timed_timer if timer else timed


def interface_class(type_name: str) -> Any:
    """The rclpy class of a message or service type (``sensor_msgs/msg/JointState``)."""
    package, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


class CipNode(Node):
    """Base of every cip_ros node.

    Class attributes: ``NAME`` (the node name and its key in the configuration), ``TASK``
    (the second half of its /diagnostics status name) and ``HARDWARE_ID``.
    """

    NAME: ClassVar[str]
    TASK: ClassVar[str]
    HARDWARE_ID: ClassVar[str] = 'none'
    USES_SIM_TIME_IN_LOCKSTEP: ClassVar[bool] = True
    """A loop node follows /clock in lock-step; the plant, which publishes it, does not."""
    CHAIN_PLACE: ClassVar[int] = 0
    """Place in a sample's chain (1 = encoder_driver ... 5 = the node taking the stepper
    command; 0 = not in it), for housekeeping (cip_ros.ros.housekeeping)."""

    def __init__(self, **kwargs: Any) -> None:
        namespace = kwargs.pop('namespace', None) or ''
        super().__init__(self.NAME, namespace=namespace, **kwargs)
        self.full_name = self.get_fully_qualified_name()
        route_core_logging(self)
        self.log = ThrottledLog(self)
        self.timer_clock = Clock(clock_type=ClockType.STEADY_TIME)
        """This node's steady clock for timers that are never reset (one per node keeps
        the timers of each clock few; see cip_ros.ros.clocks)."""
        self.fault: str | None = None
        self.faults = 0
        self.realtime = True
        self.monitor = LoopMonitor(True)
        self.diagnostics: NodeDiagnostics | None = None
        self._max_age_ns = 0
        self._max_future_ns = 0
        self._lockstep_future_ns = 0
        self._sim_now_ns = -1 << 62  # lock-step: the newest reading of the /clock
        self._single: list[tuple[SinglePublisher, Subscription[Any]]] = []
        self.interfaces = INTERFACES[self.NAME]
        if self.CHAIN_PLACE:
            HOUSEKEEPING.register(self, self.CHAIN_PLACE)

    # Parameters ---------------------------------------------------------------------
    def declare_config(self, prepare: Callable[[Config], Prepared],
                       apply: Callable[[Config, Prepared], None] | None = None, *,
                       computed: tuple[tuple[str, Any], ...] = ()
                       ) -> NodeParameters[Prepared]:
        """Declare this node's parameters; fix its time base from ``mode``."""
        guarded_apply = None if apply is None else self._guard_apply(apply)
        params = NodeParameters(self, self.NAME, prepare, guarded_apply, computed=computed,
                                fixed=not self.interfaces.runtime_changes)
        self.realtime = params.config.mode == 'realtime'
        sim_time = self.get_parameter('use_sim_time').value is True
        if self.realtime and sim_time:
            raise ConfigError(f'node {self.get_fully_qualified_name()}: mode = realtime runs on '
                              f'the wall clock with every safety check on; use_sim_time:=true '
                              f'would make it follow /clock (leave use_sim_time false)')
        if not self.realtime and not sim_time and self.USES_SIM_TIME_IN_LOCKSTEP:
            self.set_parameters([Parameter('use_sim_time', value=True)])
        self.monitor = LoopMonitor(self.realtime)
        return params

    def _guard_apply(self, apply: Callable[[Config, Prepared], None]
                     ) -> Callable[[Config, Prepared], None]:
        def guarded(config: Config, prepared: Prepared) -> None:
            previous = callback_of(self)
            try:
                apply(config, prepared)
            except Exception as err:  # the node's safe state instead of a dead process
                self._callback_failed('parameter change', err)
            finally:
                callback_done(previous)
        return guarded

    # Endpoints, as the node's declaration has them ----------------------------------------
    def publisher(self, topic: Topic) -> Publisher[Any]:
        """The publisher of ``topic`` the node declares (cip_ros.graph.interfaces)."""
        declared = self.interfaces.publication(topic)
        if declared is None:
            raise LookupError(f'{self.NAME} does not declare a publisher on {topic.name} '
                              f'(cip_ros/graph/interfaces.py)')
        create = self.create_publisher
        if declared.when == 'active':  # only a LifecycleNode declares one
            create = self.create_lifecycle_publisher  # type: ignore[attr-defined]
        publisher: Publisher[Any] = create(interface_class(topic.msgtype), topic.name,
                                           PROFILES[declared.qos])
        return publisher

    def subscribe(self, topic: Topic, callback: Callable[[Any], None], *,
                  raw: bool = False) -> Subscription[Any]:
        """The subscription to ``topic`` the node declares, its callback guarded.

        A loop input only its owner may publish (``owner_only``): while it has more
        publishers its samples are not used and the node is in its safe state
        (:meth:`_count_publishers`).
        """
        declared = self.interfaces.subscription(topic)
        if declared is None:
            raise LookupError(f'{self.NAME} does not declare a subscription to {topic.name} '
                              f'(cip_ros/graph/interfaces.py)')
        name = topic.name
        watch = SinglePublisher(self.resolve_topic_name(name)) if declared.owner_only else None

        def guarded(msg: Any) -> None:
            if watch is not None and watch.contested is not None:
                watch.unused += 1
                return
            previous = callback_of(self)
            try:
                callback(msg)
            except Exception as err:  # the node's safe state instead of a dead process
                self._callback_failed(f'{name} callback', err)
            finally:
                callback_done(previous)
        run = _profiled(self.NAME, name, guarded) if PROFILE else guarded
        subscription = self.create_subscription(interface_class(topic.msgtype), name, run,
                                                PROFILES[declared.qos], raw=raw)
        if watch is not None:
            if not self._single:
                self.every(PUBLISHER_CHECK_PERIOD_S, self._count_publishers, held=True)
            self._single.append((watch, subscription))
        return subscription

    def _count_publishers(self) -> None:
        for watch, subscription in self._single:
            change = watch.count(subscription.get_publisher_count())
            if change == 'contested':
                self.input_contested(watch.contested or '')
                self.publish_status()
            elif change == 'cleared':
                self.get_logger().info(f'one publisher again on {watch.topic}: its samples are '
                                       f'used again ({watch.unused} were not)')
                self.publish_status()

    def every(self, period_s: float, callback: Callable[[], None], *,
              resettable: bool = False, held: bool = False) -> Timer:
        """A steady-clock timer whose callback is guarded.

        ``resettable``: the node resets this timer, so it gets a clock of its own.
        ``held``: periodic housekeeping, held while samples flow until a sample's chain
        has ended (cip_ros.ros.housekeeping).
        """
        name = getattr(callback, '__name__', 'timer')

        def guarded() -> None:
            previous = callback_of(self)
            try:
                callback()
            except Exception as err:  # the node's safe state instead of a dead process
                self._callback_failed(f'{name} timer', err)
            finally:
                callback_done(previous)
        clock = resettable_timer_clock() if resettable else self.timer_clock
        run: Any = _profiled(self.NAME, f'{name} timer', guarded, timer=True) if PROFILE \
            else guarded
        if held:
            run = held_job(self, run)
        # The executor looks at a timer callback's signature on every call (for a
        # TimerInfo argument); a ready-made one saves it building one each time.
        run.__signature__ = NO_ARGUMENTS
        return self.create_timer(period_s, run, clock=clock)

    def serve(self, service: GraphService,
              callback: Callable[[Any, Any], Any]) -> Service[Any, Any]:
        """The service the node declares, its callback guarded.

        A failure answers with the empty response.
        """
        if service not in self.interfaces.serves:
            raise LookupError(f'{self.NAME} does not declare the service {service.name} '
                              f'(cip_ros/graph/interfaces.py)')
        name = service.local_name

        def guarded(request: Any, response: Any) -> Any:
            previous = callback_of(self)
            try:
                return callback(request, response)
            except Exception as err:  # the node's safe state instead of a dead process
                self._callback_failed(f'{name} service', err)
                return response
            finally:
                callback_done(previous)
        return self.create_service(interface_class(service.srvtype), name, guarded)

    def _callback_failed(self, where: str, err: Exception) -> None:
        self.faults += 1
        reason = f'{where} failed: {type(err).__name__}: {err}'
        first = self.fault is None
        if first:
            self.fault = reason
            self.get_logger().error(f'{reason}; entering the safe state\n'
                                    f'{traceback.format_exc()}')
        else:
            self.log.error('fault', f'{reason} (fault {self.faults})')
        try:
            self.enter_safe_state(reason)
        except Exception as again:  # the last resort must not throw either
            self.get_logger().error(f'safe state failed too: {type(again).__name__}: {again}')
        if first and self.diagnostics is not None:
            self.diagnostics.publish()

    def enter_safe_state(self, reason: str) -> None:
        """Stop doing what could move the cart; every node overrides this."""

    def input_contested(self, reason: str) -> None:
        """A single-publisher input has more publishers: by default, the safe state."""
        self.get_logger().error(f'{reason}; entering the safe state')
        self.enter_safe_state(reason)

    # Input stamps ---------------------------------------------------------------------
    def set_input_limits(self, config: Config) -> None:
        """Take the input-age and future-stamp limits of ``safety.*``."""
        self._max_age_ns = int(round(config.safety.max_input_age_s * 1e9))
        self._max_future_ns = int(round(config.safety.max_future_s * 1e9))
        self._lockstep_future_ns = self._max_future_ns + CLOCK_PERIOD_NS

    def check_input_time(self, stamp_ns: int) -> None:
        """Raise MessageError for an input stamp too old (real time) or ahead of now.

        Now is the wall clock in real time and the simulation's /clock in lock-step, where
        the limit is ``safety.max_future_s`` plus the /clock period (CLOCK_PERIOD_NS).
        """
        if self.realtime:
            now = time.time_ns()
            check_sample_age(stamp_ns, now, self._max_age_ns)
            check_not_future(stamp_ns, now, self._max_future_ns)
        elif stamp_ns > self._sim_now_ns + self._lockstep_future_ns:
            # Simulated time only grows: a stamp within the limit of an older reading is
            # within it of the current one, so the clock is read only when it might not be.
            # /clock comes every CLOCK_PERIOD_NS of simulated time, so it may lag the newest
            # sample by up to that.
            self._sim_now_ns = self.get_clock().now().nanoseconds
            check_not_future(stamp_ns, self._sim_now_ns, self._lockstep_future_ns)

    # Diagnostics ----------------------------------------------------------------------
    def publish_status(self) -> None:
        """Publish the /diagnostics status now (a safety event)."""
        if self.diagnostics is not None:
            self.diagnostics.publish()

    def start_diagnostics(self, period_s: float) -> NodeDiagnostics:
        """The node's /diagnostics status, every ``period_s`` and on demand."""
        self.diagnostics = NodeDiagnostics(self, self.TASK, self.HARDWARE_ID, self.monitor,
                                           self._status, self.publisher(DIAGNOSTICS),
                                           self.run_time_ns)
        self.every(period_s, self.diagnostics.publish, held=True)
        return self.diagnostics

    def run_time_ns(self) -> int:
        """The run's clock now: simulated time in lock-step, the wall clock in real time.

        A loop node's ROS clock is that (use_sim_time in lock-step); the plant, which makes
        simulated time, and the recorder, which follows it, say so themselves.
        """
        return int(self.get_clock().now().nanoseconds)

    def sample_done(self, stamp_ns: int) -> None:
        """Count the output for the sample stamped ``stamp_ns``; at the chain's end, more.

        At the end of this process's chain (the node with the highest ``CHAIN_PLACE``)
        one held housekeeping job runs (cip_ros.ros.housekeeping).
        """
        self.monitor.output(stamp_ns)
        HOUSEKEEPING.chain_done(self.CHAIN_PLACE)

    def destroy_node(self) -> None:
        """Leave the process's housekeeping, then destroy the node."""
        HOUSEKEEPING.unregister(self)
        super().destroy_node()

    def _status(self) -> NodeStatus:
        level, message, own = self.health()
        values = [('node', self.full_name), *own,
                  ('rejected_messages', self.log.rejected), ('faults', self.faults)]
        if self._single:
            values.append(('samples_unused_while_contested',
                           sum(w.unused for w, _ in self._single)))
        if self.CHAIN_PLACE:
            values += status_values()
            if self.realtime:
                values.append(('longest_chain_gap_ms', HOUSEKEEPING.longest_gap_ns() / 1e6))
        if self.fault is not None:
            return Health.ERROR, f'fault: {self.fault}', values
        contested = [w.contested for w, _ in self._single if w.contested is not None]
        if contested:
            return Health.ERROR, contested[0], values
        if self.CHAIN_PLACE:
            level, message = degraded(level, message)
        return level, message, values

    def health(self) -> NodeStatus:
        """The node's own level, message and key-value pairs."""
        return Health.OK, 'running', ()
