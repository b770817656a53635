"""The pytest plugin as another package's tests meet it: found through its entry point.

A package of its own in a temporary folder (not under this repository's test/, so none
of its conftest applies) copies the example controller and asks for ``cip_graph``: the
good controller's test passes; the one whose controller lets the pendulum fall fails with
the reason and the kept bag.
"""

from __future__ import annotations

from pathlib import Path
import shutil
import subprocess
import sys

import pytest

from cip_ros.ros.domains import DomainClashError, reserve_domain
from cip_ros.testing.graph_run import domain_range, graph_command, GraphSpec, run_graph
from cip_ros.testing.results import RunFailure

EXAMPLES = Path(__file__).resolve().parents[1] / 'examples'
OTHER_PACKAGES_TEST = """
from balance_controller import BalanceController


def test_balances(cip_graph):
    cip_graph(without=('controller',), nodes=[BalanceController], duration_s=4.0
              ).assert_balanced()


def test_falls(cip_graph):
    def idle(**kwargs):
        return BalanceController(gain_scale=0.0, **kwargs)
    cip_graph(without=('controller',), nodes=[idle], duration_s=3.0).assert_balanced()
"""


def _other_package(tmp_path: Path) -> Path:
    package = tmp_path / 'my_controller_pkg'
    (package / 'test').mkdir(parents=True)
    shutil.copy(EXAMPLES / 'balance_controller.py', package / 'test')
    (package / 'test' / 'test_my_controller.py').write_text(OTHER_PACKAGES_TEST)
    return package


def _pytest(package: Path, *options: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           '--rootdir', str(package), *options, 'test'], cwd=package,
                          capture_output=True, text=True, timeout=600)


def test_another_packages_tests_get_the_fixtures_and_the_reasons(tmp_path: Path) -> None:
    out = _pytest(_other_package(tmp_path))
    assert out.returncode == 1, out.stdout + out.stderr
    assert '1 failed, 1 passed' in out.stdout, out.stdout
    assert 'FAILED test/test_my_controller.py::test_falls' in out.stdout, out.stdout
    assert 'the pendulum fell: |theta| reached' in out.stdout, out.stdout
    assert 'bag kept at ' in out.stdout, out.stdout


def test_the_fixtures_come_from_the_entry_point(tmp_path: Path) -> None:
    out = _pytest(_other_package(tmp_path), '-p', 'no:cip_ros', '-k', 'balances')
    assert "fixture 'cip_graph' not found" in out.stdout, out.stdout


def test_only_loop_nodes_can_be_left_out(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"without = \['plant_sim'\]: only loop nodes"):
        graph_command(GraphSpec(without=('plant_sim',)), tmp_path / 'bag')


def test_a_domain_with_another_runs_nodes_is_refused(tmp_path: Path) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    domain = reserve_domain(1, 101)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    intruder = Node('someone_elses_node', namespace='/lab', context=context)
    try:
        with pytest.raises(DomainClashError, match=rf'ROS domain {domain} already has nodes of '
                                                   r'another run: /lab/someone_elses_node'):
            run_graph(GraphSpec(duration_s=1.0), tmp_path, domain=domain)
    finally:
        intruder.destroy_node()
        rclpy.try_shutdown(context=context)
    assert not (tmp_path / 'graph.log').exists()  # nothing was started


def test_without_rclpy_the_fixture_says_what_to_install(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, 'rclpy', None)
    with pytest.raises(RunFailure, match='needs rclpy, the ROS 2 client library, which is '
                                         'not installed .*source a ROS 2 installation'):
        run_graph(GraphSpec(duration_s=1.0), tmp_path, domain=reserve_domain(1, 101))


@pytest.mark.parametrize(('text', 'expected'), [('', (1, 101)), ('40-49', (40, 49)),
                                                ('7', (7, 7))])
def test_the_domains_runs_take(text: str, expected: tuple[int, int]) -> None:
    assert domain_range({'CIP_ROS_TEST_DOMAINS': text}) == expected


@pytest.mark.parametrize(('text', 'message'), [
    ('a-b', r"CIP_ROS_TEST_DOMAINS='a-b': expected first-last"),
    ('90-300', r"'90-300': domains must satisfy 0 <= first <= last <= 232"),
    ('50-40', r"'50-40': domains must satisfy")])
def test_bad_domain_ranges_are_named(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        domain_range({'CIP_ROS_TEST_DOMAINS': text})
