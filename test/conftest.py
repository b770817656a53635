"""Shared fixtures of the test tiers, and the tier of every test module.

Tiers (docs/tests.md), one per module, as markers: ``fast`` (ROS-free or in-process
without timing, seconds in all: ``./scripts/run-tests --fast``), ``graph`` (node graphs
in one process or as processes, lock-step), ``realtime`` (on the wall clock: real-time
graphs, the rig path over ptys, the firmware), ``slow`` (builds and long runs).
"""

from __future__ import annotations

from pathlib import Path

from graph_tools import MAX_RETRIES_PER_TEST, RETRIES
import pytest

from cip_ros.core.config import Config
from cip_ros.core.scenarios import get_scenario, Scenario

HERE = Path(__file__).resolve().parent
TIERS = {
    'core': 'fast', 'sim': 'fast', 'analysis': 'fast', 'studies': 'fast', 'house': 'fast',
    'graph/test_wire.py': 'fast', 'graph/test_security.py': 'graph',
    'device/test_codec.py': 'fast', 'device/test_host.py': 'fast',
    'device/test_virtual_rig.py': 'realtime', 'device/test_rig_session.py': 'realtime',
    'device/test_host_spec.py': 'fast', 'device/test_host_rig.py': 'realtime',
    'device/test_rig_check.py': 'realtime',
    'bags/test_bags.py': 'fast', 'bags/test_bag_failures.py': 'fast',
    'bags/test_bag_readers.py': 'graph',
    'ros/test_launch.py': 'fast', 'ros/test_transport.py': 'fast',
    'ros/test_housekeeping.py': 'fast', 'ros/test_stops.py': 'graph',
    'ros/test_realtime.py': 'fast', 'nodes/test_realtime_graph.py': 'realtime',
    'nodes/test_nodes.py': 'graph', 'nodes/test_hostile.py': 'graph',
    'nodes/test_run_description.py': 'graph', 'nodes/test_processes.py': 'slow',
    'nodes/test_safety_graph.py': 'realtime', 'nodes/test_rig_graph.py': 'realtime',
    'nodes/test_rig_lifecycle.py': 'realtime', 'firmware': 'realtime',
    'tools/test_cli_inputs.py': 'slow', 'tools/test_experiment.py': 'slow',
    'examples': 'graph', 'testing': 'graph',
}
"""Tier by folder, or by file where a folder holds more than one."""


def tier_of(path: Path) -> str | None:
    """The tier of a test module (None: not listed)."""
    relative = path.resolve().relative_to(HERE).as_posix()
    return TIERS.get(relative) or TIERS.get(relative.split('/', 1)[0])


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test with its module's tier."""
    for item in items:
        tier = tier_of(Path(str(item.fspath)))
        if tier is not None:
            item.add_marker(getattr(pytest.mark, tier))


@pytest.fixture
def config() -> Config:
    """The paper's configuration (defaults)."""
    return Config()


@pytest.fixture
def stabilization() -> Scenario:
    """The paper's stabilisation scenario."""
    return get_scenario('stabilization')


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """List every start-up that was tried again, so no retry passes unseen."""
    total = sum(len(v) for v in RETRIES.values())
    terminalreporter.section(f'graph start-ups tried again: {total}')
    for test, reasons in RETRIES.items():
        for reason in reasons:
            terminalreporter.write_line(f'{test}: {reason}')


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run when one test needed more than one retry."""
    over = {t: r for t, r in RETRIES.items() if len(r) > MAX_RETRIES_PER_TEST}
    if over and exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
        for test, reasons in over.items():
            print(f'\n{test} needed {len(reasons)} retries (at most '
                  f'{MAX_RETRIES_PER_TEST} allowed): {"; ".join(reasons)}')
