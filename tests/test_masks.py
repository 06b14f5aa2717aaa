"""The action mask rule, without SUMO."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cav_core.masks import action_mask, action_masks, mask_row
from cav_core.observe import EMPTY_OBSERVATION, observe, vehicle_observation
from cav_core.spec import CavSpec
from msgs_schema.actions import ACCELERATIONS_MPS2, DECELERATION_ACTIONS, NOOP_ACTION
from msgs_schema.records import OdomReading

DT, VMAX, MIN_GAP = 0.1, 15.0, 5.0
NOOP_ONLY = [0, 0, 0, 1, 0, 0, 0]


def mask(speed: float, gap: float = math.inf, occupied: bool = True) -> list[int]:
    return action_mask(occupied, speed, gap, DT, VMAX, MIN_GAP).tolist()


def papers_row(occupied: bool, speed: float, gap: float) -> list[int]:
    """The paper's mask re-derived here, independently of :mod:`cav_core.masks`: an action is
    available iff the speed after one step, ``v + a*dt``, stays in ``[0, v_max]`` (1e-9
    tolerance) and, closer than the minimum gap to the obstacle, iff it is a deceleration; the
    no-op alone when nothing else is left; an empty slot has the no-op only."""
    if not occupied:
        return list(NOOP_ONLY)
    row = [
        int(-1e-9 <= speed + a * DT <= VMAX + 1e-9 and (a < 0.0 or gap >= MIN_GAP))
        for a in ACCELERATIONS_MPS2
    ]
    return row if any(row) else list(NOOP_ONLY)


def test_empty_slot_has_only_the_noop() -> None:
    assert mask(7.0, occupied=False) == NOOP_ONLY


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
    assert mask(0.1, gap=1.0) == NOOP_ONLY
    assert mask(0.0, gap=1.0) == NOOP_ONLY


@given(st.floats(0.0, 15.0), st.floats(0.0, 200.0) | st.just(math.inf), st.booleans())
def test_mask_invariants(speed: float, gap: float, occupied: bool) -> None:
    row = action_mask(occupied, speed, gap, DT, VMAX, MIN_GAP)
    assert row.dtype == np.int8 and row.shape == (7,)
    assert row.sum() >= 1
    if not occupied:
        assert row.tolist() == NOOP_ONLY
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


# Hand-computed rows of the paper's mask (actions +1.5, +2.5, +3.5, 0, -1.5, -2.5, -3.5 m/s^2;
# one step changes the speed by +0.15, +0.25, +0.35, 0, -0.15, -0.25, -0.35 m/s).
PAPERS_ROWS_FAR = {  # gap >= 5 m (no obstacle within the minimum gap): speed bounds only
    0.0: [1, 1, 1, 1, 0, 0, 0],
    0.1: [1, 1, 1, 1, 0, 0, 0],  # 0.1 - 0.15 < 0
    0.2: [1, 1, 1, 1, 1, 0, 0],  # 0.2 - 0.25 < 0
    0.3: [1, 1, 1, 1, 1, 1, 0],  # 0.3 - 0.35 < 0
    0.35: [1, 1, 1, 1, 1, 1, 1],  # 0.35 - 0.35 = 0 (to rounding): at rest, still in bounds
    7.0: [1, 1, 1, 1, 1, 1, 1],
    14.65: [1, 1, 1, 1, 1, 1, 1],  # 14.65 + 0.35 = 15 (to rounding): on the limit, legal
    14.7: [1, 1, 0, 1, 1, 1, 1],  # 15.05 > 15
    14.8: [1, 0, 0, 1, 1, 1, 1],  # 14.95 legal, 15.05 not
    14.9: [0, 0, 0, 1, 1, 1, 1],
    15.0: [0, 0, 0, 1, 1, 1, 1],
}
PAPERS_ROWS_CLOSE = {  # gap < 5 m: decelerations that keep the speed >= 0, else the no-op
    0.0: NOOP_ONLY,
    0.1: NOOP_ONLY,
    0.2: [0, 0, 0, 0, 1, 0, 0],
    0.3: [0, 0, 0, 0, 1, 1, 0],
    0.35: [0, 0, 0, 0, 1, 1, 1],
    7.0: [0, 0, 0, 0, 1, 1, 1],
    14.65: [0, 0, 0, 0, 1, 1, 1],
    14.7: [0, 0, 0, 0, 1, 1, 1],
    14.8: [0, 0, 0, 0, 1, 1, 1],
    14.9: [0, 0, 0, 0, 1, 1, 1],
    15.0: [0, 0, 0, 0, 1, 1, 1],
}


@pytest.mark.parametrize("gap", [0.0, 1.0, 4.9, 5.0, 10.0, 150.0, math.inf])
@pytest.mark.parametrize("speed", sorted(PAPERS_ROWS_FAR))
def test_without_the_stopping_rule_the_mask_is_the_papers(speed: float, gap: float) -> None:
    """``stop_margin_m=None`` (safety shield off): the hand-computed rows of the paper's mask."""
    expected = PAPERS_ROWS_FAR[speed] if gap >= MIN_GAP else PAPERS_ROWS_CLOSE[speed]
    assert expected == papers_row(True, speed, gap)  # the tables and the re-derivation agree
    assert action_mask(True, speed, gap, DT, VMAX, MIN_GAP, None).tolist() == expected
    assert mask_row(True, speed, gap, DT, VMAX, MIN_GAP, None) == expected
    assert action_mask(False, speed, gap, DT, VMAX, MIN_GAP, None).tolist() == NOOP_ONLY


@given(
    st.booleans(),
    st.floats(0.0, 15.0) | st.sampled_from(sorted(PAPERS_ROWS_FAR)),
    st.floats(0.0, 200.0) | st.sampled_from([MIN_GAP, math.nextafter(MIN_GAP, 0.0), math.inf]),
)
def test_without_the_stopping_rule_the_mask_follows_the_papers_rule(
    occupied: bool, speed: float, gap: float
) -> None:
    assert mask_row(occupied, speed, gap, DT, VMAX, MIN_GAP, None) == papers_row(
        occupied, speed, gap
    )


@pytest.mark.parametrize(
    ("speed", "gap", "shielded", "papers"),
    [
        # 10 m/s, 15 m from the obstacle: the slack before the step is 15 - 100/7 = 0.71 m, already
        # below the 1 m margin. After a step with a (v' = 10 + 0.1a, step d = (10 + v')/2 * 0.1)
        # the slack 15 - d - v'^2/7 is -0.73 (+1.5), -0.29 (0), 0.15 (-1.5), 0.43 (-2.5): all
        # below 1 m, so only full braking (always kept while moving) is left; the paper's mask
        # sees a gap >= 5 m and allows everything.
        (10.0, 15.0, [0, 0, 0, 0, 0, 0, 1], [1, 1, 1, 1, 1, 1, 1]),
        # 10 m/s at 17 m: slack after +1.5 is 17 - 1.0075 - 10.15^2/7 = 1.275 >= 1 (kept), after
        # +2.5 it is 17 - 1.0125 - 10.25^2/7 = 0.979 < 1 (masked), +3.5 worse; 0 gives 1.71.
        (10.0, 17.0, [1, 0, 0, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1, 1]),
        # At 0.2 m/s on a free road the stopping rule admits the decelerations that bring the
        # vehicle to rest within the step (clamped); the paper's mask does not.
        (0.2, math.inf, [1, 1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 0, 0]),
        # At rest there is nothing to brake, with or without the rule.
        (0.0, math.inf, [1, 1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 0, 0, 0]),
        # 2 m/s, 4 m from the obstacle (inside the minimum gap): the paper keeps the three
        # decelerations; with the rule, -1.5 leaves 4 - 0.1925 - 1.85^2/7 = 3.32 >= 1: the same.
        (2.0, 4.0, [0, 0, 0, 0, 1, 1, 1], [0, 0, 0, 0, 1, 1, 1]),
        # 5 m/s at 5.4 m: +1.5 leaves 5.4 - 0.5075 - 5.15^2/7 = 1.104 >= 1 (kept), +2.5 leaves
        # 5.4 - 0.5125 - 5.25^2/7 = 0.95 < 1 (masked). At 4.8 m (inside the minimum gap) -1.5
        # leaves 4.8 - 0.4925 - 4.85^2/7 = 0.947 < 1: only -2.5 (1.089) and -3.5 remain.
        (5.0, 5.4, [1, 0, 0, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1, 1]),
        (5.0, 4.8, [0, 0, 0, 0, 0, 1, 1], [0, 0, 0, 0, 1, 1, 1]),
    ],
)
def test_stopping_rule_against_hand_checked_rows(
    speed: float, gap: float, shielded: list[int], papers: list[int]
) -> None:
    assert mask_row(True, speed, gap, DT, VMAX, MIN_GAP, 1.0) == shielded
    assert action_mask(True, speed, gap, DT, VMAX, MIN_GAP, 1.0).tolist() == shielded
    assert mask_row(True, speed, gap, DT, VMAX, MIN_GAP, None) == papers
    assert papers_row(True, speed, gap) == papers


def test_stopping_rule_and_papers_mask_differ_at_10_mps_15_m() -> None:
    assert mask_row(True, 10.0, 15.0, DT, VMAX, MIN_GAP, 1.0) != mask_row(
        True, 10.0, 15.0, DT, VMAX, MIN_GAP, None
    )


_GAPS = st.floats(0.0, 200.0) | st.just(math.inf)
_MARGINS = st.none() | st.sampled_from([0.5, 1.0, 2.0])


@given(
    st.lists(st.tuples(st.booleans(), st.floats(0.0, 15.0), _GAPS), min_size=1, max_size=10),
    _MARGINS,
)
def test_mask_row_and_action_masks_agree(
    agents: list[tuple[bool, float, float]], margin: float | None
) -> None:
    occupied, speeds, gaps = (list(column) for column in zip(*agents, strict=True))
    batch = action_masks(occupied, speeds, gaps, DT, VMAX, MIN_GAP, margin)
    assert batch.dtype == np.int8 and batch.shape == (len(agents), 7)
    for i, (present, speed, gap) in enumerate(agents):
        row = mask_row(present, speed, gap, DT, VMAX, MIN_GAP, margin)
        assert batch[i].tolist() == row
        assert action_mask(present, speed, gap, DT, VMAX, MIN_GAP, margin).tolist() == row


SPECS = [
    CavSpec(junction_entry_m=10.4),
    CavSpec(junction_entry_m=10.4, stop_margin_m=None),
    CavSpec(junction_entry_m=12.0, v_max_mps=13.0, mask_min_gap_m=4.0, stop_margin_m=2.0,
            position_scale_m=120.0, speed_scale_mps=13.0),
]


@given(
    st.sampled_from(SPECS),
    st.integers(0, 7),
    st.floats(-100.0, 100.0),
    st.floats(-100.0, 100.0),
    st.floats(0.0, 2.0 * math.pi),
    st.floats(0.0, 15.0),
    st.floats(0.0, 150.0) | st.sampled_from([math.inf, 4.5, 4.9999999]),
)
def test_observe_is_vehicle_observation_and_mask_row(
    spec: CavSpec, slot: int, x: float, y: float, heading: float, speed: float, gap: float
) -> None:
    """``observe`` gives exactly what :func:`vehicle_observation` and :func:`mask_row` give on
    the reading and the float32 gap the range message carries, with the spec's parameters."""
    reading = OdomReading(
        1_000, "veh/0", x, y, math.sin(heading / 2), math.cos(heading / 2), speed
    )
    sensed = float(np.float32(gap))
    obs, row = observe(spec, slot, reading, gap)
    assert obs == vehicle_observation(
        slot, x, y, speed, reading.qz, reading.qw, spec.junction_entry_m, spec.normalisation,
        sensed,
    )
    assert row == mask_row(
        True, speed, sensed, spec.step_length_s, spec.v_max_mps, spec.mask_min_gap_m,
        spec.stop_margin_m,
    )
    assert len(obs) == spec.obs_dim and len(row) == spec.n_actions
    empty_obs, empty_row = observe(spec, slot, None, gap)
    assert empty_obs == EMPTY_OBSERVATION == (0.0,) * spec.obs_dim
    assert empty_row == NOOP_ONLY


@pytest.mark.parametrize("spec", SPECS, ids=["shielded", "papers", "other-scenario"])
def test_observe_on_a_grid_of_readings(spec: CavSpec) -> None:
    """The same equivalence on a fixed grid, through the gaps where the specs' minimum gaps
    (4 and 5 m) and stopping margins make the masks differ."""
    rows = set()
    for slot in range(8):
        for x, y in ((-4.8, 60.0), (4.8, -11.0), (30.0, 1.6), (0.0, 0.0)):
            for speed in (0.0, 0.2, 3.0, 7.0, 12.9, 14.9, 15.0):
                for gap in (0.5, 3.0, 4.5, 4.9999999, 5.5, 12.0, 20.0, 40.0, math.inf):
                    reading = OdomReading(0, "v/1", x, y, 0.6, 0.8, speed)
                    obs, row = observe(spec, slot, reading, gap)
                    sensed = float(np.float32(gap))
                    assert obs == vehicle_observation(
                        slot, x, y, speed, 0.6, 0.8, spec.junction_entry_m, spec.normalisation,
                        sensed,
                    )
                    assert row == mask_row(
                        True, speed, sensed, spec.step_length_s, spec.v_max_mps,
                        spec.mask_min_gap_m, spec.stop_margin_m,
                    )
                    rows.add(tuple(row))
    assert len(rows) >= 5  # the grid reaches several distinct masks


def test_observe_rejects_a_slot_out_of_range() -> None:
    with pytest.raises(ValueError, match="slot 8"):
        observe(CavSpec(junction_entry_m=10.4), 8, None, math.inf)
