"""The pytest plugin of cip_ros: fixtures that run the simulated rig with your own nodes.

Installed with the package (the ``pytest11`` entry point ``cip_ros``), so any package's
tests can use them (docs/testing.md):

- ``cip_graph``: a function that runs plant_sim (and the project's loop nodes you do not
  replace) in lock-step with your nodes, records a bag and returns a
  :class:`~cip_ros.testing.results.RunResult`;
- ``cip_graph_realtime``: the same on the wall clock.

Each run gets a ROS domain of its own (held with a lock, so parallel runs never share one)
and a folder under pytest's ``tmp_path`` for its bag and logs, kept after the test.

    def test_my_controller_balances(cip_graph):
        result = cip_graph(without=('controller',), nodes=[MyController])
        result.assert_balanced()
        result.assert_below('iae_x', 1.0)
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from cip_ros.testing.results import RunResult

Runner = Callable[..., 'RunResult']


def _runner(folder: Path, mode: str) -> Runner:
    # Imported when a test asks for a fixture: pytest loads this plugin in every test run
    # of the machine, which must not need the analysis packages.
    from cip_ros.testing.graph_run import GraphSpec, run_graph
    runs = [0]

    def run(**options: Any) -> RunResult:
        """Run the graph (GraphSpec's fields as keywords); the result of its bag."""
        runs[0] += 1
        spec = GraphSpec(mode=mode, **options)
        return run_graph(spec, folder / f'run{runs[0]}')
    return run


@pytest.fixture
def cip_graph(tmp_path: Path) -> Runner:
    """Run the simulated rig in lock-step with nodes of your own (see the module)."""
    return _runner(tmp_path, 'lockstep')


@pytest.fixture
def cip_graph_realtime(tmp_path: Path) -> Runner:
    """Run the simulated rig in real time with nodes of your own (see the module)."""
    return _runner(tmp_path, 'realtime')
