"""The Fast DDS transport a cip_ros process chooses from its environment."""

from __future__ import annotations

import logging
from pathlib import Path
import xml.etree.ElementTree as ET

import pytest

from cip_ros.nodes import transport
from cip_ros.nodes.transport import (
    choose_transport,
    FASTDDS_TRANSPORTS,
    LOOPBACK_UDP_PROFILE,
    transport_chosen,
)


def test_default_is_udp_only_and_a_set_builtin_transport_is_kept() -> None:
    env: dict[str, str] = {}
    assert choose_transport(env)[0] == logging.DEBUG
    assert env == {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'} and FASTDDS_TRANSPORTS == 'UDPv4'
    env = {'FASTDDS_BUILTIN_TRANSPORTS': 'SHM', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}
    choose_transport(env)
    assert env == {'FASTDDS_BUILTIN_TRANSPORTS': 'SHM', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}


@pytest.mark.parametrize('builtin', [None, 'UDPv4'])
def test_localhost_discovery_runs_from_the_loopback_udp_profile(builtin: str | None) -> None:
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    if builtin:
        env['FASTDDS_BUILTIN_TRANSPORTS'] = builtin
    level, message = choose_transport(env)
    assert level == logging.INFO and 'loopback UDP' in message
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
    assert env['FASTDDS_DEFAULT_PROFILES_FILE'] == str(LOOPBACK_UDP_PROFILE)


@pytest.mark.parametrize('name, value', [
    ('FASTDDS_DEFAULT_PROFILES_FILE', '/etc/lab/fastdds.xml'),
    ('ROS_STATIC_PEERS', '192.168.1.20'),
    ('FASTDDS_BUILTIN_TRANSPORTS', 'DEFAULT'),
])
def test_localhost_discovery_with_the_users_own_choice_is_left_with_a_warning(
        name: str, value: str) -> None:
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', name: value}
    before = dict(env)
    level, message = choose_transport(env)
    assert env == before
    assert level == logging.WARNING
    assert f'{name}={value}' in message and 'shared memory' in message


def test_localhost_discovery_without_the_profile_file_is_left_with_a_warning(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(transport, 'LOOPBACK_UDP_PROFILE', tmp_path / 'missing.xml')
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    level, message = choose_transport(env)
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    assert level == logging.WARNING and 'missing.xml missing' in message


def test_the_environment_is_restored_after_the_context() -> None:
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'HOME': '/root'}
    with transport_chosen(env) as (level, _):
        assert level == logging.INFO and env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
        assert env['FASTDDS_BUILTIN_TRANSPORTS'] == 'UDPv4'
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'HOME': '/root'}


def test_another_rmw_is_left_alone() -> None:
    env = {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp',
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    before = dict(env)
    choose_transport(env)
    assert env == before
    env = {'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    choose_transport(env)
    assert env['FASTDDS_BUILTIN_TRANSPORTS'] == 'UDPv4'


def test_the_profile_is_udp_on_loopback_with_unicast_discovery_only() -> None:
    ns = {'d': 'http://www.eprosima.com'}
    root = ET.parse(LOOPBACK_UDP_PROFILE).getroot()
    transports = root.findall('.//d:transport_descriptor', ns)
    assert [t.findtext('d:type', namespaces=ns) for t in transports] == ['UDPv4']
    assert [a.text for a in transports[0].findall('.//d:address', ns)] == ['127.0.0.1']
    participant = root.find('.//d:participant', ns)
    assert participant is not None and participant.get('is_default_profile') == 'true'
    assert participant.findtext('.//d:useBuiltinTransports', namespaces=ns) == 'false'
    assert participant.find('.//d:metatrafficMulticastLocatorList', ns) is None
    peers = participant.findall('.//d:initialPeersList//d:address', ns)
    assert [p.text for p in peers] == ['127.0.0.1']
