"""The action mask rule, without SUMO."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from msgs_schema.actions import ACCELERATIONS_MPS2, DECELERATION_ACTIONS, NOOP_ACTION
from sim_bridge.masks import action_mask, action_masks

DT, VMAX, MIN_GAP = 0.1, 15.0, 5.0


def mask(speed: float, gap: float = math.inf, occupied: bool = True) -> list[int]:
    return action_mask(occupied, speed, gap, DT, VMAX, MIN_GAP).tolist()


def test_empty_slot_has_only_the_noop() -> None:
    assert mask(7.0, occupied=False) == [0, 0, 0, 1, 0, 0, 0]


def test_free_road_mid_speed_allows_everything() -> None:
    assert mask(7.0) == [1] * 7


def test_accelerations_that_exceed_the_speed_limit_are_masked() -> None:
    assert mask(14.9) == [0, 0, 0, 1, 1, 1, 1]
    assert mask(14.8) == [1, 0, 0, 1, 1, 1, 1]  # 14.8 + 0.15 = 14.95 is still legal
    assert mask(15.0) == [0, 0, 0, 1, 1, 1, 1]


def test_decelerations_below_zero_are_masked() -> None:
    assert mask(0.0) == [1, 1, 1, 1, 0, 0, 0]
    assert mask(0.2) == [1, 1, 1, 1, 1, 0, 0]  # 0.2 - 0.15 >= 0, 0.2 - 0.25 < 0


def test_too_close_to_the_leader_only_decelerations() -> None:
    assert mask(7.0, gap=4.9) == [0, 0, 0, 0, 1, 1, 1]
    assert mask(7.0, gap=5.0) == [1] * 7  # the rule is strictly "closer than"


def test_too_close_and_too_slow_to_brake_keeps_the_noop() -> None:
    assert mask(0.1, gap=1.0) == [0, 0, 0, 1, 0, 0, 0]
    assert mask(0.0, gap=1.0) == [0, 0, 0, 1, 0, 0, 0]


@given(st.floats(0.0, 15.0), st.floats(0.0, 200.0) | st.just(math.inf), st.booleans())
def test_mask_invariants(speed: float, gap: float, occupied: bool) -> None:
    row = action_mask(occupied, speed, gap, DT, VMAX, MIN_GAP)
    assert row.dtype == np.int8 and row.shape == (7,)
    assert row.sum() >= 1
    if not occupied:
        assert row.tolist() == [0, 0, 0, 1, 0, 0, 0]
        return
    for index in np.flatnonzero(row):
        if index != NOOP_ACTION or row.sum() > 1:
            assert -1e-9 <= speed + ACCELERATIONS_MPS2[index] * DT <= VMAX + 1e-9
    if gap < MIN_GAP:
        allowed = set(np.flatnonzero(row).tolist())
        assert allowed <= set(DECELERATION_ACTIONS) or allowed == {NOOP_ACTION}


def test_batch_equals_single() -> None:
    speeds = [0.0, 3.0, 14.95, 7.0]
    gaps = [math.inf, 2.0, 10.0, 4.0]
    occupied = [True, True, True, False]
    batch = action_masks(occupied, speeds, gaps, DT, VMAX, MIN_GAP)
    for i in range(4):
        single = action_mask(occupied[i], speeds[i], gaps[i], DT, VMAX, MIN_GAP)
        assert batch[i].tolist() == single.tolist()


def test_without_the_stopping_rule_the_mask_is_the_papers() -> None:
    """``stop_margin_m=None`` (safety shield off) leaves rules 1-4 exactly as above."""
    for speed in (0.0, 0.2, 7.0, 14.9):
        for gap in (1.0, 4.9, 10.0, math.inf):
            assert (
                action_mask(True, speed, gap, DT, VMAX, MIN_GAP, None).tolist()
                == mask(speed, gap)
            )
