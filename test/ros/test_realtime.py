"""The real-time set-up of a process of loop nodes: which threads, which requests.

The scheduling itself is test/core/test_scheduling.py's; a graph under it is
test/nodes/test_realtime_graph.py's.
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import pytest

from cip_ros.core.config import Config, RealtimeConfig
from cip_ros.core.errors import ConfigError
from cip_ros.core.health import Health
from cip_ros.core.scheduling import LoopThreads
from cip_ros.ros.realtime import (
    dds_receive_threads,
    degraded,
    set_up,
    status_values,
    user_data_port,
)


@pytest.mark.parametrize(('port', 'domain', 'user'), [
    (22661, 61, True),  # unicast user data of participant 0
    (22663, 61, True),  # ... of participant 1
    (22651, 61, True),  # multicast user data
    (22660, 61, False),  # unicast discovery of participant 0
    (22662, 61, False),
    (22650, 61, False),  # multicast discovery
    (7411, 0, True), (7410, 0, False), (7001, 0, False), (22661, 60, False)])
def test_the_receive_threads_of_user_data_are_told_from_discovery(
        port: int, domain: int, user: bool) -> None:
    assert user_data_port(port, domain) is user


def test_the_loop_threads_are_found_by_name() -> None:
    names = {1: 'python', 2: 'dds.ev.0', 3: 'dds.udp.7410', 4: 'dds.udp.7411',
             5: 'dds.udp.7400', 6: 'dds.shm.7413', 7: 'dds.udp.7001'}
    assert dds_receive_threads(0, names) == {4: 'dds.udp.7411', 6: 'dds.shm.7413'}


def _node(place: int, **realtime: object) -> SimpleNamespace:
    config = replace(Config(), realtime=RealtimeConfig(**realtime))  # type: ignore[arg-type]
    return SimpleNamespace(CHAIN_PLACE=place, params=SimpleNamespace(config=config))


def test_a_process_without_loop_nodes_keeps_normal_scheduling() -> None:
    threads = LoopThreads()
    assert set_up([_node(0, priority=30)], threads) is None  # the recorder alone
    assert threads.threads == {} and threads.refusals == []


def test_off_records_the_executor_thread_and_changes_nothing() -> None:
    threads = LoopThreads()
    assert set_up([_node(3), _node(4)], threads) is None
    assert list(threads.threads.values()) == ['the executor']
    assert status_values(threads) == [('realtime', 'off (normal scheduling)'),
                                      ('realtime_refused', 'nothing')]


def test_nodes_of_one_process_must_ask_for_one_set_up() -> None:
    with pytest.raises(ConfigError, match=r'different realtime.\* values \(priority 0 fifo, '
                                          r'cpu -1.*priority 30 fifo'):
        set_up([_node(3), _node(4, priority=30)], LoopThreads())


def test_a_refusal_makes_a_running_node_warn_and_leaves_worse_levels() -> None:
    threads = LoopThreads(refusals=['SCHED_FIFO 30 for the executor refused: no CAP_SYS_NICE'])
    assert degraded(Health.OK, 'running', threads) == (
        Health.WARN, 'running; SCHED_FIFO 30 for the executor refused: no CAP_SYS_NICE')
    assert degraded(Health.ERROR, 'tripped', threads) == (Health.ERROR, 'tripped')
    assert degraded(Health.OK, 'running', LoopThreads()) == (Health.OK, 'running')
