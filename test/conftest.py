"""Shared fixtures of the test tiers."""

from __future__ import annotations

from graph_tools import RETRIES
import pytest

from cip_ros.core.config import Config
from cip_ros.core.scenarios import get_scenario, Scenario


@pytest.fixture
def config() -> Config:
    """The paper's configuration (defaults)."""
    return Config()


@pytest.fixture
def stabilization() -> Scenario:
    """The paper's stabilisation scenario."""
    return get_scenario('stabilization')


MAX_RETRIES_PER_TEST = 1
"""A test whose graph needed more start-ups than this fails the run."""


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
