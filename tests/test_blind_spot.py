"""The blind spot of V2V without a road side (experiments/blind_spot.py): the stopping test by
hand, and on a development episode whose one collision is a human who became a CAV already
committed, that collision is counted as the blind spot's."""

from __future__ import annotations

import pytest

from cav_core.masks import MAX_BRAKE_MPS2
from cav_core.v2v_rule import STOP_MARGIN_M
from experiments.blind_spot import committed, main, measure


def test_committed_is_the_stopping_rules_reach_past_the_hold_point() -> None:
    dt = 0.1
    # 10 m/s: one step (1 m) then v^2 / 2b, plus the margin
    reach = -20.0 + 1.0 + 100.0 / (2.0 * MAX_BRAKE_MPS2) + STOP_MARGIN_M
    assert committed(-20.0, 10.0, reach - 0.01, dt)
    assert not committed(-20.0, 10.0, reach + 0.01, dt)
    assert not committed(-50.0, 0.0, -50.0 + STOP_MARGIN_M + 0.01, dt)


@pytest.mark.sumo
def test_the_collision_of_a_human_who_became_a_committed_cav_is_counted() -> None:
    """Development seed 1150 at 150 veh/h/lane: v2v-fcfs's one collision is slot 2's new CAV,
    a human that took the slot at its stop line at 7.3 m/s, into slot 0's through CAV."""
    result = measure("v2v-fcfs", 150.0, 1, 1150)
    totals = result["totals"]
    assert totals["collisions"] == 1 == totals["collisions_of_committed"]
    assert 1 <= totals["committed_on_arrival"] <= totals["new_cavs"]


def test_scenario_overrides_are_checked_before_any_episode(capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    assert main(["--set", "initial_speed"]) == 2  # not NAME=VALUE
    assert main(["--set", "road_side=zones"]) == 2  # the blind spot is without a road side
    assert main(["--set", "initial_speed=sometimes"]) == 2  # not a value of the field
    err = capsys.readouterr().err
    assert "not NAME=VALUE" in err and "road_side" in err and "initial_speed" in err


@pytest.mark.sumo
def test_overrides_reach_the_scenario() -> None:
    """The same development episode with random initial speeds is another episode."""
    rest = measure("v2v-fcfs", 150.0, 1, 1150)
    moving = measure("v2v-fcfs", 150.0, 1, 1150, {"initial_speed": "random"})
    assert moving["overrides"] == {"initial_speed": "random"}
    assert moving["episodes_counts"] != rest["episodes_counts"]
