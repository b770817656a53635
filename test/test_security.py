"""The SROS2 policy names what each running node publishes, subscribes to and serves."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
import xml.etree.ElementTree as ElementTree

from graph_tools import fresh_domain_id
import pytest
from rclpy.node import Node
from rclpy.task import Future

from cip_ros.graph.description import GraphArguments, INTERFACES
from cip_ros.graph.security import policy, ROS_PUBLISHED, ROS_SERVICES
from cip_ros.nodes.sim_graph import compose
from cip_ros.nodes.spin import spin_nodes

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


def test_running_nodes_use_what_the_policy_allows(monkeypatch: pytest.MonkeyPatch,
                                                  tmp_path: Path) -> None:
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

    graph = GraphArguments(record=True, bag_path=str(tmp_path / 'bag'))
    assert spin_nodes(compose(graph), ['--ros-args'], until=inspect) == 0
    profiles = _policy_profiles()
    ros_topics = {_absolute(t, '') for t in ROS_PUBLISHED}
    for node, used in seen.items():
        allowed = profiles[node]
        ros_services = {_absolute(s, node) for s in ROS_SERVICES}
        assert used['publish'] - ros_topics <= allowed['publish'], node
        assert used['subscribe'] <= allowed['subscribe'], node
        assert used['reply'] - ros_services <= allowed['reply'], node
