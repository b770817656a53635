"""A controller of one's own against the simulated rig, judged from the recorded bag.

The examples of docs/testing.md: the ``cip_graph`` fixture (the pytest plugin that comes
with cip_ros) runs plant_sim and the project's loop nodes in lock-step, leaves out the ones
a test replaces, and hands back the run's result.
"""

from __future__ import annotations

from balance_controller import BalanceController
import pytest

from cip_ros.testing.results import RunFailure


def test_my_controller_balances_the_pendulum(cip_graph) -> None:  # noqa: ANN001
    result = cip_graph(without=('controller',), nodes=[BalanceController], duration_s=10.0)
    result.assert_balanced()
    result.assert_below('iae_x', 1.0)
    assert result.dropped_samples == 0


def test_a_controller_that_does_nothing_fails_with_the_reason(cip_graph) -> None:  # noqa: ANN001
    def idle(**kwargs: object) -> BalanceController:
        return BalanceController(gain_scale=0.0, **kwargs)  # type: ignore[arg-type]
    result = cip_graph(without=('controller',), nodes=[idle], duration_s=3.0)
    assert not result.balanced
    with pytest.raises(RunFailure, match=r'the pendulum fell: \|theta\| reached .* rad >= '
                                         r'safety.fall_angle_rad = 0.5 rad \(bag kept at '):
        result.assert_balanced()


def test_the_projects_controller_with_another_alpha(cip_graph) -> None:  # noqa: ANN001
    """-p alpha:=0.3 against the default 0.7: both balance; Table III's trend."""
    low = cip_graph(parameters={'alpha': 0.3}, duration_s=20.0)
    default = cip_graph(duration_s=20.0)
    low.assert_balanced()
    default.assert_balanced()
    iae_x, _, ratio = low.compare(default)['iae_x']
    assert iae_x < default.index('iae_x') and ratio < 1.0


def test_a_stand_in_that_never_answers_fails_in_bounded_time(cip_graph) -> None:  # noqa: ANN001
    with pytest.raises(RunFailure, match=r'no /cip/command for sample \d+ within 1 s'):
        cip_graph(without=('controller',), nodes=[Silent], duration_s=3.0,
                  answer_timeout_s=1.0)


class Silent(BalanceController):
    """Arms, then never answers a sample."""

    def on_state(self, msg: object) -> None:
        """Drop the sample."""
