"""The paper's kinematics, without SUMO."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cav_core.kinematics import apply_action, next_speed, step_distance
from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS, NOOP_ACTION, action_index

DT, VMAX = 0.1, 15.0


def test_action_table_is_the_papers() -> None:
    assert ACCELERATIONS_MPS2 == (1.5, 2.5, 3.5, 0.0, -1.5, -2.5, -3.5)
    assert N_ACTIONS == 7 and NOOP_ACTION == 3


def test_unclamped_step_is_the_papers_formula() -> None:
    distance, speed = apply_action(10.0, 2, DT, VMAX)  # +3.5 m/s^2
    assert distance == pytest.approx(10.0 * 0.1 + 0.5 * 3.5 * 0.01)
    assert speed == pytest.approx(10.35)


def test_clamped_speed_clamps_the_acceleration_too() -> None:
    # 14.9 m/s + 3.5 m/s^2 would pass 15 m/s: the effective acceleration is 1 m/s^2.
    assert next_speed(14.9, 3.5, DT, VMAX) == 15.0
    assert step_distance(14.9, 3.5, DT, VMAX) == pytest.approx(14.9 * 0.1 + 0.5 * 1.0 * 0.01)
    # Braking to rest: 0.1 m/s at -3.5 m/s^2 lands on 0, effective deceleration -1 m/s^2.
    assert next_speed(0.1, -3.5, DT, VMAX) == 0.0
    assert step_distance(0.1, -3.5, DT, VMAX) == pytest.approx(0.1 * 0.1 / 2)


@given(st.floats(0.0, 15.0), st.sampled_from(range(N_ACTIONS)))
def test_speed_stays_in_bounds_and_distance_is_non_negative(speed: float, action: int) -> None:
    distance, new_speed = apply_action(speed, action, DT, VMAX)
    assert 0.0 <= new_speed <= VMAX
    assert distance >= -1e-12
    assert distance <= VMAX * DT + 1e-12


@pytest.mark.parametrize("bad", [-1, 7, 3.0, True, None])
def test_bad_action_index_raises(bad: object) -> None:
    with pytest.raises(ValueError, match="action"):
        apply_action(5.0, bad, DT, VMAX)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [math.nan, math.inf, 0.7, -1.0, "1.5"])
def test_action_index_of_an_acceleration_rejects_non_levels(bad: object) -> None:
    with pytest.raises(ValueError):
        action_index(bad)  # type: ignore[arg-type]


def test_action_index_round_trips() -> None:
    for index, level in enumerate(ACCELERATIONS_MPS2):
        assert action_index(level) == index
