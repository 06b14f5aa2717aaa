"""The action mask rule, without SUMO."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cav_core.kinematics import next_speed, step_distance
from cav_core.layout import ARM_DIRECTIONS, SLOTS
from cav_core.masks import (
    MAX_BRAKE_MPS2,
    action_mask,
    action_masks,
    junction_speed_bound,
    mask_row,
)
from cav_core.observe import (
    EMPTY_OBSERVATION,
    observe,
    stop_line_distance_m,
    vehicle_observation,
)
from cav_core.spec import CavSpec, SpecError
from msgs_schema.actions import ACCELERATIONS_MPS2, DECELERATION_ACTIONS, NOOP_ACTION
from msgs_schema.records import OdomReading

DT, VMAX, MIN_GAP = 0.1, 15.0, 5.0
NOOP_ONLY = [0, 0, 0, 1, 0, 0, 0]
LEFT_MPS = 9.26
"""SUMO's speed on the left turns' internal lanes in the default network."""
JUNCTION_LIMITS = (VMAX, LEFT_MPS) * 4
"""The default scenario's junction limits: throughs at the speed limit, left turns at 9.26."""
B = MAX_BRAKE_MPS2
FULL_BRAKE = ACCELERATIONS_MPS2.index(-B)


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
    CavSpec(junction_entry_m=10.4, junction_speed_mps=JUNCTION_LIMITS),
    CavSpec(junction_entry_m=10.4, stop_margin_m=None, junction_speed_mps=JUNCTION_LIMITS),
]


def expected_row(spec: CavSpec, slot: int, x: float, y: float, speed: float,
                 sensed: float) -> list[int]:
    """:func:`mask_row` with the spec's parameters and rule 6's bound of the slot."""
    bound = junction_speed_bound(
        speed, stop_line_distance_m(slot, x, y, spec.junction_entry_m),
        spec.junction_speed_of(slot), spec.step_length_s, spec.v_max_mps,
    )
    return mask_row(True, speed, sensed, spec.step_length_s, spec.v_max_mps,
                    spec.mask_min_gap_m, spec.stop_margin_m, bound)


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
    assert row == expected_row(spec, slot, x, y, speed, sensed)
    if not spec.junction_speed_mps:
        assert row == mask_row(
            True, speed, sensed, spec.step_length_s, spec.v_max_mps, spec.mask_min_gap_m,
            spec.stop_margin_m,
        )
    assert len(obs) == spec.obs_dim and len(row) == spec.n_actions
    empty_obs, empty_row = observe(spec, slot, None, gap)
    assert empty_obs == EMPTY_OBSERVATION == (0.0,) * spec.obs_dim
    assert empty_row == NOOP_ONLY


@pytest.mark.parametrize(
    "spec", SPECS,
    ids=["shielded", "papers", "other-scenario", "limits-shielded", "limits-papers"],
)
def test_observe_on_a_grid_of_readings(spec: CavSpec) -> None:
    """The same equivalence on a fixed grid, through the gaps where the specs' minimum gaps
    (4 and 5 m) and stopping margins make the masks differ, and through positions before, at
    and inside the stop lines where the junction limits bind."""
    rows = set()
    for slot in range(8):
        for x, y in ((-4.8, 60.0), (4.8, -11.0), (30.0, 1.6), (0.0, 0.0), (-1.6, 14.0),
                     (1.6, -10.4), (12.0, 1.6), (-10.0, -1.6)):
            for speed in (0.0, 0.2, 3.0, 7.0, 12.9, 14.9, 15.0):
                for gap in (0.5, 3.0, 4.5, 4.9999999, 5.5, 12.0, 20.0, 40.0, math.inf):
                    reading = OdomReading(0, "v/1", x, y, 0.6, 0.8, speed)
                    obs, row = observe(spec, slot, reading, gap)
                    sensed = float(np.float32(gap))
                    assert obs == vehicle_observation(
                        slot, x, y, speed, 0.6, 0.8, spec.junction_entry_m, spec.normalisation,
                        sensed,
                    )
                    assert row == expected_row(spec, slot, x, y, speed, sensed)
                    rows.add(tuple(row))
    assert len(rows) >= 5  # the grid reaches several distinct masks


def test_observe_rejects_a_slot_out_of_range() -> None:
    with pytest.raises(ValueError, match="slot 8"):
        observe(CavSpec(junction_entry_m=10.4), 8, None, math.inf)


# ------------------------------------------------------------------ rule 6: junction speed limits
def curve_slack(speed: float, to_line: float, limit: float = LEFT_MPS) -> float:
    """``G = v_j^2 + 2 b d - v^2``: at least 0 while full braking still reaches ``v_j`` by the
    line."""
    return limit * limit + 2.0 * B * to_line - speed * speed


def step_keeps_the_curve(speed: float, accel: float, to_line: float, limit: float) -> float:
    """The rule's condition after one step of ``accel`` from ``(speed, to_line)``, as a margin
    (``>= 0``: kept), re-derived from the kinematics: before the line full braking must still
    reach ``v_j`` by it, inside the speed must stay at most ``v_j``."""
    after = next_speed(speed, accel, DT, VMAX)
    if to_line < 0.0:
        return limit - after
    return curve_slack(after, to_line - step_distance(speed, accel, DT, VMAX), limit)


@pytest.mark.parametrize("limit", [LEFT_MPS, 5.0, 14.0])
def test_junction_bound_is_the_largest_speed_brute_force(limit: float) -> None:
    """The closed-form bound against a search over ``v'`` in steps of 1e-4 m/s: the largest
    ``v' <= v_max`` that satisfies ``v'^2 <= v_j^2 + 2 b (d - (v + v') dt / 2)``."""
    candidates = np.arange(0.0, VMAX + 5e-5, 1e-4)
    for speed in np.linspace(0.0, VMAX, 31):
        for to_line in (0.0, 0.01, 0.5, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 60.0):
            ok = candidates**2 <= limit**2 + 2 * B * (to_line - (speed + candidates) * DT / 2)
            brute = candidates[ok].max() if ok.any() else -math.inf
            bound = junction_speed_bound(float(speed), to_line, limit, DT, VMAX)
            assert bound <= VMAX
            assert brute - 1e-9 <= bound <= brute + 1e-4, (speed, to_line, bound, brute)
            if bound < VMAX:  # the bound is the root: the condition holds with equality there
                residual = bound**2 + B * DT * bound - (limit**2 + 2 * B * to_line - B * DT * speed)
                assert abs(residual) < 1e-9
    for speed in (0.0, 9.0, 15.0):
        for inside in (-1e-12, -0.5, -12.0):
            assert junction_speed_bound(speed, inside, limit, DT, VMAX) == limit


@given(
    st.floats(0.0, VMAX),
    st.floats(-20.0, 60.0),
    st.sampled_from([LEFT_MPS, 4.0, 12.5]),
    st.sampled_from([None, 1.0]),
)
def test_rule_6_admits_exactly_the_steps_that_keep_the_curve(
    speed: float, to_line: float, limit: float, margin: float | None
) -> None:
    """Far from obstacles, an action other than full braking is available iff rule 2 admits it
    and its step keeps the rule's condition (checked away from the boundary, where rounding
    decides); full braking stays whenever rule 2 admits it."""
    bound = junction_speed_bound(speed, to_line, limit, DT, VMAX)
    row = mask_row(True, speed, math.inf, DT, VMAX, MIN_GAP, margin, bound)
    unbounded = mask_row(True, speed, math.inf, DT, VMAX, MIN_GAP, margin)
    assert row[FULL_BRAKE] == unbounded[FULL_BRAKE]
    for i, accel in enumerate(ACCELERATIONS_MPS2):
        if i == FULL_BRAKE or row == NOOP_ONLY:
            continue
        kept = step_keeps_the_curve(speed, accel, to_line, limit)
        if abs(kept) > 1e-6:
            assert row[i] == (unbounded[i] and kept > 0), (i, kept)


@pytest.mark.parametrize("margin", [None, 1.0])
@pytest.mark.parametrize("start_speed", [0.0, 6.0, 12.0, 15.0])
@pytest.mark.parametrize("limit", [LEFT_MPS, 5.0])
def test_greedy_driving_enters_the_turn_at_most_at_the_limit(
    margin: float | None, start_speed: float, limit: float
) -> None:
    """The strongest available acceleration on every step (the ``accelerate`` policy), from
    60 m before the line through 20 m of the junction: never above the curve before the line,
    never above the limit inside, and not far below it either (the rule is not overcautious)."""
    speed, to_line = start_speed, 60.0
    peak_inside = 0.0
    while to_line > -20.0:
        bound = junction_speed_bound(speed, to_line, limit, DT, VMAX)
        row = mask_row(True, speed, math.inf, DT, VMAX, MIN_GAP, margin, bound)
        accel = max((ACCELERATIONS_MPS2[i] for i, ok in enumerate(row) if ok))
        to_line -= step_distance(speed, accel, DT, VMAX)
        speed = next_speed(speed, accel, DT, VMAX)
        if to_line >= 0.0:
            assert curve_slack(speed, to_line, limit) >= -1e-6
        else:
            assert speed <= limit + 1e-9
            peak_inside = max(peak_inside, speed)
    assert peak_inside >= limit - 0.5


@pytest.mark.parametrize("margin", [None, 1.0])
def test_full_braking_keeps_a_vehicle_on_the_curve(margin: float | None) -> None:
    """From exactly on the curve (``G = 0``), full braking is always available and keeps
    ``G`` (exactly, up to rounding): the vehicle reaches the line at ``v_j``."""
    to_line = 15.0
    speed = math.sqrt(LEFT_MPS**2 + 2 * B * to_line)  # 13.8 m/s
    assert speed < VMAX
    steps = 0
    while to_line >= 0.0:
        bound = junction_speed_bound(speed, to_line, LEFT_MPS, DT, VMAX)
        row = mask_row(True, speed, math.inf, DT, VMAX, MIN_GAP, margin, bound)
        assert row[FULL_BRAKE] == 1
        assert not any(row[:FULL_BRAKE])  # on the curve: nothing milder keeps it
        to_line -= step_distance(speed, -B, DT, VMAX)
        speed = next_speed(speed, -B, DT, VMAX)
        assert abs(curve_slack(speed, to_line)) < 1e-9
        steps += 1
    assert speed <= LEFT_MPS + 1e-9 and steps > 10
    # below the curve full braking keeps the vehicle below it
    speed, to_line = 8.0, 12.0
    before = curve_slack(speed, to_line)
    to_line -= step_distance(speed, -B, DT, VMAX)
    speed = next_speed(speed, -B, DT, VMAX)
    assert curve_slack(speed, to_line) == pytest.approx(before, abs=1e-9)


@given(st.floats(0.0, VMAX), st.floats(-20.0, 40.0), st.sampled_from([None, 1.0]),
       st.floats(0.0, 200.0) | st.just(math.inf))
def test_above_the_curve_only_decelerations_remain(
    speed: float, to_line: float, margin: float | None, gap: float
) -> None:
    """A vehicle above the curve (before the line) or above the limit (inside) keeps no
    acceleration and no no-op; before the line only full braking is left."""
    inside = to_line < 0.0
    above = speed > LEFT_MPS + 1e-6 if inside else curve_slack(speed, to_line) < -1e-6
    if not above:
        return
    bound = junction_speed_bound(speed, to_line, LEFT_MPS, DT, VMAX)
    row = mask_row(True, speed, gap, DT, VMAX, MIN_GAP, margin, bound)
    available = {i for i, ok in enumerate(row) if ok}
    assert available <= set(DECELERATION_ACTIONS)
    assert FULL_BRAKE in available
    if not inside:
        assert available == {FULL_BRAKE}
    else:
        for i in available - {FULL_BRAKE}:
            assert speed + ACCELERATIONS_MPS2[i] * DT <= LEFT_MPS + 1e-9


@given(st.floats(0.0, VMAX), st.floats(-20.0, 60.0), st.sampled_from([VMAX, 15.5, math.inf]),
       st.floats(0.0, 200.0) | st.just(math.inf), st.sampled_from([None, 1.0]))
def test_limits_at_or_above_the_speed_limit_change_nothing(
    speed: float, to_line: float, limit: float, gap: float, margin: float | None
) -> None:
    """Throughs (limit 15 = v_max) and specs without limits: the mask of rules 1-5."""
    bound = junction_speed_bound(speed, to_line, limit, DT, VMAX)
    assert bound == VMAX
    assert mask_row(True, speed, gap, DT, VMAX, MIN_GAP, margin, bound) == mask_row(
        True, speed, gap, DT, VMAX, MIN_GAP, margin
    )


def test_through_slots_observe_as_without_limits() -> None:
    """The throughs' limit is the speed limit: their observations and masks are those of a spec
    without junction limits, before, at and beyond the stop line."""
    limited = CavSpec(junction_entry_m=10.4, junction_speed_mps=JUNCTION_LIMITS)
    plain = CavSpec(junction_entry_m=10.4)
    for slot in (0, 2, 4, 6):
        dx, dy = ARM_DIRECTIONS[SLOTS[slot].arm]
        for along in (40.0, 12.0, 10.4, 5.0, -3.0):  # from the centre, on the arm's axis
            for speed in (0.0, 9.5, 14.0, 15.0):
                reading = OdomReading(0, "v", along * dx, along * dy, 0.0, 1.0, speed)
                assert observe(limited, slot, reading, 30.0) == observe(plain, slot, reading, 30.0)


def test_left_turner_inside_the_junction_is_capped() -> None:
    """A left turner inside the junction at the limit may keep its speed but not exceed it; at
    12 m/s it must brake (only the decelerations that end at or below 9.26, and full braking)."""
    spec = CavSpec(junction_entry_m=10.4, junction_speed_mps=JUNCTION_LIMITS)
    inside = OdomReading(0, "v", -1.6, 5.0, 0.0, 1.0, LEFT_MPS)  # slot 1: north arm
    assert observe(spec, 1, inside, math.inf)[1] == [0, 0, 0, 1, 1, 1, 1]
    fast = OdomReading(0, "v", -1.6, 5.0, 0.0, 1.0, 9.5)
    assert observe(spec, 1, fast, math.inf)[1] == [0, 0, 0, 0, 0, 1, 1]  # 9.5-0.15 > 9.26
    assert observe(spec, 0, fast, math.inf)[1] == [1] * 7  # the through beside it: free


# ------------------------------------------------------------------ spec JSON with the limits
def test_spec_json_round_trip_with_junction_limits() -> None:
    spec = CavSpec(junction_entry_m=10.4, junction_speed_mps=JUNCTION_LIMITS)
    values = spec.as_dict()
    assert values["junction_speed_mps"] == list(JUNCTION_LIMITS)
    back = CavSpec.from_json(spec.to_json())
    assert back == spec and isinstance(back.junction_speed_mps, tuple)
    assert CavSpec.from_json(CavSpec(junction_entry_m=10.4).to_json()).junction_speed_mps == ()
    assert spec.junction_speed_of(1) == LEFT_MPS
    assert CavSpec(junction_entry_m=10.4).junction_speed_of(1) == math.inf
    other = CavSpec(junction_entry_m=10.4)
    assert [d.split(":")[0] for d in spec.differences(other)] == ["junction_speed_mps"]


def test_spec_json_is_strict_about_junction_limits() -> None:
    values = CavSpec(junction_entry_m=10.4, junction_speed_mps=JUNCTION_LIMITS).as_dict()
    missing = dict(values)
    del missing["junction_speed_mps"]
    with pytest.raises(SpecError, match=r"missing \['junction_speed_mps'\]"):
        CavSpec.from_dict(missing)
    with pytest.raises(SpecError, match="junction_speed_mps must be a list"):
        CavSpec.from_dict({**values, "junction_speed_mps": 9.26})
    for bad in ([9.26] * 7, [9.26] * 9, [*JUNCTION_LIMITS[:7], 0.0], [*JUNCTION_LIMITS[:7], -1.0],
                [*JUNCTION_LIMITS[:7], True], [*JUNCTION_LIMITS[:7], "9"]):
        with pytest.raises(SpecError, match="junction_speed_mps"):
            CavSpec.from_dict({**values, "junction_speed_mps": bad})
    with pytest.raises(SpecError, match="junction_speed_mps"):
        CavSpec.from_json(json.dumps({**values, "junction_speed_mps": [math.nan] * 8}))
    with pytest.raises(SpecError, match="junction_speed_mps"):
        CavSpec(junction_entry_m=10.4, junction_speed_mps=(math.inf,) * 8)
    with pytest.raises(SpecError, match="junction_speed_mps"):
        CavSpec(junction_entry_m=10.4, junction_speed_mps=list(JUNCTION_LIMITS))  # type: ignore[arg-type]
