"""The Fast DDS transport a cip_ros process chooses from its environment."""

from __future__ import annotations

import logging
from pathlib import Path
import xml.etree.ElementTree as ET

import pytest

from cip_ros.ros import transport
from cip_ros.ros.transport import (
    choose_transport,
    CWD_PROFILE,
    FASTDDS_TRANSPORTS,
    localhost_discovery,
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


@pytest.mark.parametrize('given, extra', [
    ('LOCALHOST', {}),
    ('LOCALHOST', {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}),
    ('LOCALHOST', {'FASTDDS_DEFAULT_PROFILES_FILE': str(LOOPBACK_UDP_PROFILE)}),
    ('localhost', {}),  # rcl takes a value it does not know for LOCALHOST
])
def test_localhost_discovery_runs_from_the_loopback_udp_profile(
        given: str, extra: dict[str, str], monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': given, **extra}
    assert localhost_discovery(env)
    level, message = choose_transport(env)
    assert level == logging.INFO and 'loopback UDP' in message
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
    assert env['FASTDDS_DEFAULT_PROFILES_FILE'] == str(LOOPBACK_UDP_PROFILE)


@pytest.mark.parametrize('given', ['', 'OFF', 'SUBNET', 'SYSTEM_DEFAULT'])
def test_other_discovery_ranges_are_not_localhost(given: str) -> None:
    assert not localhost_discovery({'ROS_AUTOMATIC_DISCOVERY_RANGE': given})
    assert not localhost_discovery({})


def test_localhost_discovery_in_a_larger_program_is_left_to_rmw_fastrtps() -> None:
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    level, message = choose_transport(env, fresh_process=False)
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    assert level == logging.INFO and 'shared memory included' in message


def test_a_profile_in_the_working_directory_is_the_users_choice(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    (tmp_path / CWD_PROFILE).write_text('<dds/>')
    monkeypatch.chdir(tmp_path)
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    level, message = choose_transport(env)
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    assert level == logging.WARNING and CWD_PROFILE in message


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
