"""Each node's declaration (cip_ros.graph.interfaces): the running nodes, the policy, the wiring.

What the composed nodes create is compared with their declarations and with the SROS2
policy made from them; the graphs' inputs with their publishers.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
import xml.etree.ElementTree as ElementTree

from graph_tools import fresh_domain_id
import pytest
from rclpy.node import Node
from rclpy.task import Future

from cip_ros.graph.description import describe, GraphArguments
from cip_ros.graph.interfaces import INTERFACES, publishers_of
from cip_ros.graph.security import (
    policy,
    ROS_PUBLISHED,
    ROS_SERVICES,
    service_names,
    topic_names,
)
from cip_ros.nodes.sim_graph import compose
from cip_ros.ros.spin import spin_nodes

NAMESPACE = '/cip'


def _absolute(name: str, node: str) -> str:
    if name.startswith('~/'):
        return f'{NAMESPACE}/{node}/{name[2:]}'
    return name if name.startswith('/') else f'{NAMESPACE}/{name}'


def _policy_profiles() -> dict[str, dict[str, set[str]]]:
    root = ElementTree.fromstring(policy(NAMESPACE))
    out: dict[str, dict[str, set[str]]] = {}
    for profile in root.iter('profile'):
        node = profile.get('node', '')
        kinds: dict[str, set[str]] = {'publish': set(), 'subscribe': set(), 'reply': set()}
        for group in profile:
            for kind in kinds:
                if group.get(kind) == 'ALLOW':
                    kinds[kind] |= {_absolute(e.text or '', node) for e in group}
        out[node] = kinds
    return out


def test_the_policy_lists_every_node_of_the_graph() -> None:
    profiles = _policy_profiles()
    assert set(profiles) == set(INTERFACES)
    assert _absolute('~/arm', 'controller') in profiles['controller']['reply']
    assert '/cip/command' in profiles['controller']['publish']
    assert '/cip/command' not in profiles['state_estimator']['publish']


def _declared(node: str) -> dict[str, set[str]]:
    interfaces = INTERFACES[node]
    return {'publish': {_absolute(n, node) for n in topic_names(
                node, tuple(p.topic for p in interfaces.publishes))},
            'subscribe': {_absolute(n, node) for n in topic_names(
                node, tuple(s.topic for s in interfaces.subscribes))},
            'reply': {_absolute(n, node) for n in service_names(node, interfaces)}}


@pytest.mark.parametrize('sim', [True, False], ids=['sim_graph', 'rig_graph'])
def test_running_nodes_create_only_what_they_declare_and_the_policy_allows(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, sim: bool) -> None:
    """Both composed graphs, recorder included (the rig's bridge unconfigured)."""
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    seen: dict[str, dict[str, set[str]]] = {}

    def inspect(nodes: Sequence[Node]) -> Future[bool]:
        for node in nodes:
            name = node.get_name()
            topics = {'publish': node.get_publisher_names_and_types_by_node(name, NAMESPACE),
                      'subscribe': node.get_subscriber_names_and_types_by_node(name, NAMESPACE),
                      'reply': node.get_service_names_and_types_by_node(name, NAMESPACE)}
            seen[name] = {k: {n for n, _ in v} for k, v in topics.items()}
        done = Future[bool]()
        done.set_result(True)
        return done

    graph = GraphArguments(sim=sim, record=True, bag_path=str(tmp_path / 'bag'))
    assert spin_nodes(compose(graph), ['--ros-args'], until=inspect) == 0
    assert set(seen) == {n.name for n in describe(graph)}
    profiles = _policy_profiles()
    ros_topics = {_absolute(t, '') for t in ROS_PUBLISHED}
    for node, used in seen.items():
        ros_services = {_absolute(s, node) for s in ROS_SERVICES}
        own = {'publish': used['publish'] - ros_topics, 'subscribe': used['subscribe'],
               'reply': used['reply'] - ros_services}
        declared, allowed = _declared(node), profiles[node]
        for kind, names in own.items():
            assert names <= declared[kind], (node, kind, names - declared[kind])
            assert names <= allowed[kind], (node, kind, names - allowed[kind])


@pytest.mark.parametrize('sim', [True, False], ids=['sim_graph', 'rig_graph'])
def test_every_input_of_a_graph_has_one_publisher_in_it(sim: bool) -> None:
    """The wiring: each owner-only input of a described graph has its one owner there."""
    nodes = {n.name for n in describe(GraphArguments(sim=sim, record=True))}
    for name in nodes:
        for sub in INTERFACES[name].subscribes:
            owners = [n for n in publishers_of(sub.topic) if n in nodes]
            if sub.owner_only:
                assert len(owners) == 1, (name, sub.topic.name, owners)
            elif not sub.when:
                assert owners or sub.topic.others, (name, sub.topic.name)


def test_a_node_cannot_create_an_endpoint_it_does_not_declare(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import rclpy

    from cip_ros.graph.topics import COMMAND, PUSH
    from cip_ros.nodes.state_estimator import StateEstimator
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    rclpy.init()
    try:
        node = StateEstimator(namespace=NAMESPACE)
        with pytest.raises(LookupError, match='does not declare a publisher on command'):
            node.publisher(COMMAND)
        with pytest.raises(LookupError, match='does not declare a subscription to push'):
            node.subscribe(PUSH, lambda msg: None)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
