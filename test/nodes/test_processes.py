"""Graph tests: real processes, started as ``ros2 run`` would start them.

Each test uses its own ROS_DOMAIN_ID and waits for matched endpoints or services,
never a fixed sleep: the plant does not start before its subscribers are there.
"""

from __future__ import annotations

import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import time
from typing import Any

from graph_tools import (
    fastdds_transports,
    fresh_domain_id,
    Probe,
    ROOT,
    ros_context,
    ros_env,
    stop_all,
    thread_names,
)
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter_client import AsyncParameterClient

from cip_ros.core.config import Config, load_config
from cip_ros.core.design import design_sliding_surface
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.scenarios import Scenario
from cip_ros.graph.description import describe, GraphArguments, ros_arguments
from cip_ros.tools.programs import PROGRAMS

PARAMS = str(ROOT / 'config' / 'cip_ros.yaml')


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """cip_ros built with colcon into a temporary workspace; its install/ folder."""
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / 'cip_ros'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', '__pycache__', '*.egg-info', 'reports'))
    env = dict(os.environ)
    env['PATH'] = f'{Path(sys.executable).parent}:{env["PATH"]}'
    out = subprocess.run(['colcon', 'build', '--base-paths', 'src'], cwd=ws, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return ws / 'install'


def test_every_installed_path_the_docs_name_is_installed(colcon_install: Path) -> None:
    named = set()
    for page in [ROOT / 'README.md', *sorted((ROOT / 'docs').glob('*.md'))]:
        named |= set(re.findall(r'share/cip_ros/([\w./-]+\w)', page.read_text()))
    assert len(named) >= 6, named
    share = colcon_install / 'cip_ros' / 'share' / 'cip_ros'
    assert not {p for p in named if not (share / p).exists()}, named


def ros2_run(install: Path, executable: str, args: list[str], domain_id: int,
             log: Path) -> subprocess.Popen[bytes]:
    """What ``ros2 run cip_ros EXE ARGS`` does: source the workspace, exec lib/cip_ros/EXE."""
    exe = install / 'cip_ros' / 'lib' / 'cip_ros' / executable
    assert exe.is_file(), f'{exe} is not installed'
    script = f'. "{install}/setup.sh" && exec "{exe}" "$@"'
    handle = log.open('wb')
    env = ros_env(domain_id)
    env['PATH'] = f'{Path(sys.executable).parent}:{env["PATH"]}'
    return subprocess.Popen(['bash', '-c', script, executable, *args], env=env,
                            stdout=handle, stderr=subprocess.STDOUT)


def _controller_parameters(install: Path, args: list[str], log: Path,
                           names: list[str]) -> list[Any]:
    """Start the installed controller as ``ros2 run`` does and read parameters back."""
    domain = fresh_domain_id()
    proc = ros2_run(install, 'controller', args, domain, log)
    try:
        with ros_context(domain) as context:
            node = rclpy.create_node('checker', context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            client = AsyncParameterClient(node, '/cip/controller')
            assert client.wait_for_services(timeout_sec=30.0), 'controller never came up'
            future = client.get_parameters(names)
            executor.spin_until_future_complete(future, timeout_sec=10.0)
            values = list(future.result().values)
            node.destroy_node()
    finally:
        stop_all([proc])
    assert proc.returncode == 0, log.read_text()
    return values


def test_ros2_run_controller_with_alpha(colcon_install: Path, tmp_path: Path) -> None:
    """The design card's command, then a file that says otherwise and an override that wins."""
    values = _controller_parameters(colcon_install, ['--ros-args', '-p', 'alpha:=0.7'],
                                    tmp_path / 'card.log',
                                    ['alpha', 'controller_type', 'gains.k', 'gains.c'])
    alpha, kind, k, c = (values[0].double_value, values[1].string_value,
                         list(values[2].double_array_value), list(values[3].double_array_value))
    assert alpha == 0.7
    assert kind == 'smc'
    surface = design_sliding_surface(Config().model, Config().controller)
    np.testing.assert_allclose(k, surface.lqr.k, rtol=1e-12)
    np.testing.assert_allclose(c, surface.c, rtol=1e-12)
    params = tmp_path / 'rig.yaml'
    params.write_text('/**:\n  ros__parameters:\n    alpha: 0.5\n    k_sw: 2.5\n'
                      '    controller_type: ilqr\n')
    values = _controller_parameters(
        colcon_install, ['--ros-args', '--params-file', str(params), '-p', 'alpha:=0.3'],
        tmp_path / 'override.log', ['alpha', 'k_sw', 'controller_type'])
    assert values[0].double_value == 0.3       # the override wins over the file
    assert values[1].double_value == 2.5       # the file's other values are kept
    assert values[2].string_value == 'ilqr'


def test_an_installed_node_runs_localhost_discovery_over_loopback_udp(
        colcon_install: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An installed node under LOCALHOST discovery runs no shared-memory transport.

    The Fast DDS profile is installed with the package, and a node started with
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST uses it.
    """
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    log = tmp_path / 'controller.log'
    domain = fresh_domain_id()
    proc = ros2_run(colcon_install, 'controller', [], domain, log)
    try:
        # The participant, and its transports' threads, come with the first node.
        deadline = time.monotonic() + 30.0
        names = thread_names(proc.pid)
        while not fastdds_transports(names) and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)
            names = thread_names(proc.pid)
        time.sleep(0.5)  # all of them
        names = thread_names(proc.pid)
    finally:
        stop_all([proc])
    text = log.read_text()
    assert 'fastdds_loopback_udp.xml' in text, text
    assert fastdds_transports(names) == {'udp'}, sorted(names)
    # Nor multicast discovery (the domain's multicast port, RTPS's 7400 + 250 d): the
    # profile, not only UDP, is in use.
    assert f'dds.udp.{7400 + 250 * domain}' not in names, sorted(names)
    assert proc.returncode == 0, text


def _observe(domain: int, until_exit: subprocess.Popen[bytes], timeout: float) -> Probe:
    """Record with a probe until the process exits."""
    with ros_context(domain) as context:
        executor = SingleThreadedExecutor(context=context)
        probe = Probe(context=context)
        executor.add_node(probe)
        deadline = time.monotonic() + timeout
        while until_exit.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(20):  # what is still in flight
            executor.spin_once(timeout_sec=0.01)
        probe.destroy_node()
    assert until_exit.poll() is not None, 'the plant did not finish in time'
    return probe


def test_five_processes_balance_in_lockstep(colcon_install: Path, tmp_path: Path,
                                            stabilization: Scenario) -> None:
    domain = fresh_domain_id()
    # As the launch file starts them: the graph description's command lines.
    graph = GraphArguments(params_file=PARAMS, extra={'sim.duration_s': 5.0,
                                                      'sim.wait_for_subscribers': 2})
    processes = {n.name: ros2_run(colcon_install, n.executable, ros_arguments(n, graph),
                                  domain, tmp_path / f'{n.name}.log')
                 for n in describe(graph)}
    plant = processes.pop('plant_sim')
    loop = list(processes.values())
    try:
        probe = _observe(domain, plant, timeout=180.0)
    finally:
        stop_all([plant, *loop])
    logs = {p.name: p.read_text() for p in tmp_path.glob('*.log')}
    assert plant.returncode == 0, logs
    _, truth, commands = probe.arrays()
    assert len(truth) == 5001, logs['plant_sim.log']
    assert np.max(np.abs(truth[-1000:, 2])) < 0.02
    ref = run_closed_loop(load_config(PARAMS), stabilization, duration_s=5.0)
    np.testing.assert_array_equal(truth, ref.true_state)
    for p in loop:
        assert p.returncode == 0, logs


def test_bad_parameter_file_exits_nonzero_with_reason(tmp_path: Path) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    alpha: 1.5\n')
    for exe in ('controller', 'sim_graph'):
        out = subprocess.run([str(Path(sys.executable).parent / exe), '--ros-args',
                              '--params-file', str(bad)], env=ros_env(fresh_domain_id()),
                             capture_output=True, text=True, timeout=60)
        assert out.returncode != 0
        assert 'alpha' in out.stderr + out.stdout and '1.5' in out.stderr + out.stdout


def test_every_node_of_the_graph_is_an_installed_executable() -> None:
    setup = (ROOT / 'setup.py').read_text()
    assert "f'{name} = cip_ros.tools.programs:{name}' for name in EXECUTABLES" in setup
    for rig in (False, True):
        for node in describe(GraphArguments(sim=not rig, record=True)):
            assert PROGRAMS.get(node.executable) == f"{node.node_class.split(':')[0]}:main", \
                node.executable
