"""Shared fixtures of the test tiers."""

from __future__ import annotations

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
