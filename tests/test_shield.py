"""The junction safety shield and the mask's stopping rule, without SUMO.

Besides the rule's cases, a closed-loop check: vehicles on all 8 approaches, driven by random
masked actions through the paper's kinematics, never occupy the junction together on conflicting
movements, and every one of them eventually crosses (no deadlock). The property checks run with
both the conservative table and the geometric one the environment reads from the generated
network (:data:`GEOMETRIC_CONFLICTS`, written out here so these tests need no SUMO;
``tests/test_conflicts.py`` checks that the network gives exactly this table).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cav_core.kinematics import apply_action
from cav_core.layout import ARMS, SLOTS
from cav_core.masks import MAX_BRAKE_MPS2, action_masks, stopping_slack_m
from cav_core.shield import CONFLICTS, movements_conflict, stop_line_obstacles
from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS

DT, VMAX, MIN_GAP, MARGIN = 0.1, 15.0, 5.0, 1.0
STRONGEST = ACCELERATIONS_MPS2.index(-MAX_BRAKE_MPS2)


def _geometrically_compatible(a: int, b: int) -> bool:
    """Compatible in the generated junction: what the conservative rule allows, plus opposite
    left turns (they pass in front of each other) and a through with the left turn that exits
    beside it onto the other lane of the same exit edge."""
    sa, sb = SLOTS[a], SLOTS[b]
    if not movements_conflict(a, b):
        return True
    opposite = (ARMS.index(sa.arm) - ARMS.index(sb.arm)) % 4 == 2
    if opposite and sa.movement == sb.movement == "left":
        return True
    return sa.movement != sb.movement and sa.out_edge == sb.out_edge


GEOMETRIC_CONFLICTS: tuple[frozenset[int], ...] = tuple(
    frozenset(b for b in range(8) if b != a and not _geometrically_compatible(a, b))
    for a in range(8)
)
"""The table :func:`sim_bridge.conflicts.junction_conflicts` reads from the default network."""
TABLES = pytest.mark.parametrize(
    "table", [CONFLICTS, GEOMETRIC_CONFLICTS], ids=["conservative", "geometric"]
)


def test_conflicts_are_symmetric_and_follow_the_layout() -> None:
    for i in range(8):
        assert i not in CONFLICTS[i]
        for j in range(8):
            assert movements_conflict(i, j) == movements_conflict(j, i) == (j in CONFLICTS[i])
    assert sum(len(c) for c in CONFLICTS) == 2 * 22
    assert not movements_conflict(0, 1)  # north through / north left: separate lanes
    assert not movements_conflict(0, 4) and not movements_conflict(2, 6)  # opposite throughs
    assert movements_conflict(0, 2)  # north through crosses west through
    assert movements_conflict(1, 4)  # north left crosses south through
    # North through and east left exit side by side onto s_out: conservatively held apart.
    assert movements_conflict(0, 7)
    assert SLOTS[7].out_edge == SLOTS[0].out_edge == "s_out"


def test_the_geometric_table_frees_six_pairs() -> None:
    for a in range(8):
        assert a not in GEOMETRIC_CONFLICTS[a] and GEOMETRIC_CONFLICTS[a] <= CONFLICTS[a]
        for b in GEOMETRIC_CONFLICTS[a]:
            assert a in GEOMETRIC_CONFLICTS[b]
    freed = {
        (a, b) for a in range(8) for b in CONFLICTS[a] - GEOMETRIC_CONFLICTS[a] if a < b
    }
    assert freed == {(0, 7), (1, 2), (3, 4), (5, 6), (1, 5), (3, 7)}


def test_a_custom_table_grants_what_the_conservative_one_holds_apart() -> None:
    """North left (slot 1) and south left (5) pass in front of each other: with a table that says
    so both are granted at once; the conservative table holds the less urgent one."""
    occupied = [False, True, False, False, False, True, False, False]
    stop = [math.inf, 10.0, math.inf, math.inf, math.inf, 12.0, math.inf, math.inf]
    speeds = [0.0, 8.0, 0.0, 0.0, 0.0, 8.0, 0.0, 0.0]
    conservative = stop_line_obstacles(occupied, stop, speeds)
    assert conservative[1] == math.inf and conservative[5] == 12.0
    freed = stop_line_obstacles(occupied, stop, speeds, conflicts=GEOMETRIC_CONFLICTS)
    assert freed[1] == freed[5] == math.inf
    # A vehicle already inside the junction counts the same way (rule 2).
    stop[1] = -2.0
    assert stop_line_obstacles(occupied, stop, speeds)[5] == 12.0
    assert stop_line_obstacles(occupied, stop, speeds, conflicts=GEOMETRIC_CONFLICTS)[5] == math.inf


def test_the_table_must_cover_every_slot() -> None:
    with pytest.raises(ValueError, match="one entry per slot"):
        stop_line_obstacles([True] * 8, [1.0] * 8, [0.0] * 8, conflicts=CONFLICTS[:4])


def test_the_more_urgent_of_two_conflicting_vehicles_is_granted() -> None:
    occupied = [True, False, True, False, False, False, False, False]
    # slot 0: 30 m at 10 m/s (slack 30 - 100/7 = 15.7); slot 2: 20 m at rest (slack 20).
    stop = [30.0, math.inf, 20.0] + [math.inf] * 5
    speeds = [10.0, 0.0, 0.0] + [0.0] * 5
    obstacles = stop_line_obstacles(occupied, stop, speeds)
    assert obstacles[0] == math.inf and obstacles[2] == 20.0
    speeds[2], speeds[0] = 10.0, 0.0  # now slot 2 (slack 5.7) is the more urgent
    obstacles = stop_line_obstacles(occupied, stop, speeds)
    assert obstacles[2] == math.inf and obstacles[0] == 30.0


def test_non_conflicting_vehicles_are_granted_together() -> None:
    occupied = [True, True, False, False, True, False, False, False]  # n through, n left, s through
    stop = [5.0, 6.0, math.inf, math.inf, 7.0, math.inf, math.inf, math.inf]
    obstacles = stop_line_obstacles(occupied, stop, [5.0] * 8)
    # n-through goes first; n-left conflicts with s-through, and is the more urgent of the two.
    assert obstacles[0] == obstacles[1] == math.inf and obstacles[4] == 7.0


def test_an_occupied_junction_holds_every_conflicting_approach() -> None:
    occupied = [True, False, True, False, True, False, False, False]
    stop = [-3.0, math.inf, 0.5, math.inf, 2.0, math.inf, math.inf, math.inf]
    obstacles = stop_line_obstacles(occupied, stop, [0.0] * 8)
    assert obstacles[0] == math.inf  # inside: nothing to stop short of any more
    assert obstacles[2] == 0.5  # crosses slot 0's path
    assert obstacles[4] == math.inf  # opposite through: no conflict
    # A released vehicle still in the junction holds conflicting movements the same way.
    occupied[0] = False
    obstacles = stop_line_obstacles(occupied, stop, [0.0] * 8, clearing_slots=[6])
    assert obstacles[2] == math.inf and obstacles[4] == 2.0


@TABLES
@given(
    st.lists(st.booleans(), min_size=8, max_size=8),
    st.lists(st.floats(-20.0, 100.0), min_size=8, max_size=8),
    st.lists(st.floats(0.0, 15.0), min_size=8, max_size=8),
    st.lists(st.integers(0, 7), max_size=3),
)
def test_granted_vehicles_never_conflict(table, occupied, stop, speeds, clearing) -> None:
    obstacles = stop_line_obstacles(occupied, stop, speeds, clearing, conflicts=table)
    occupying = set(clearing) | {s for s in range(8) if occupied[s] and stop[s] < 0}
    granted = {s for s in range(8) if occupied[s] and stop[s] >= 0 and obstacles[s] == math.inf}
    for s in granted:
        assert table[s].isdisjoint(granted | occupying)
    held = {s for s in range(8) if occupied[s] and stop[s] >= 0} - granted
    for s in held:
        assert obstacles[s] == stop[s]
    # The most urgent approach is granted unless the occupied junction blocks it.
    approaching = sorted(
        (stopping_slack_m(stop[s], speeds[s]), s) for s in range(8) if occupied[s] and stop[s] >= 0
    )
    if approaching and table[approaching[0][1]].isdisjoint(occupying):
        assert approaching[0][1] in granted


def shield_masks(speed: float, gap: float) -> list[int]:
    return action_masks([True], [speed], [gap], DT, VMAX, MIN_GAP, MARGIN)[0].tolist()


def test_stopping_rule_cases() -> None:
    # Free road: as the paper's mask, plus braking to rest from a crawl (clamped at 0).
    assert shield_masks(7.0, math.inf) == [1] * 7
    assert shield_masks(0.2, math.inf) == [1] * 7
    assert shield_masks(0.0, math.inf) == [1, 1, 1, 1, 0, 0, 0]
    # 10 m from a held stop line at 10 m/s cannot stop any more: full braking only.
    assert shield_masks(10.0, 10.0) == [0, 0, 0, 0, 0, 0, 1]
    # 30 m at 10 m/s: slack 15.7 m, everything keeps it above the margin.
    assert shield_masks(10.0, 30.0) == [1] * 7
    # At rest 1 m from the line: moving on would eat the margin; the no-op stays.
    assert shield_masks(0.0, 1.0) == [0, 0, 0, 1, 0, 0, 0]


@given(st.floats(0.0, 15.0), st.floats(0.0, 150.0))
def test_stopping_rule_keeps_the_slack(speed: float, gap: float) -> None:
    """Every admitted action leaves full braking able to stop short of the obstacle by the
    margin, or (full braking itself) keeps the slack it had: exactly while the speed stays above
    ``b*dt``, and within ``b*dt^2/8`` (4.4 mm) on the step that brings the vehicle to rest, where
    the clamped deceleration is milder than ``b``."""
    row = shield_masks(speed, gap)
    before = stopping_slack_m(gap, speed)
    for action in np.flatnonzero(row):
        distance, after_speed = apply_action(speed, int(action), DT, VMAX)
        after = stopping_slack_m(gap - distance, after_speed)
        assert after >= min(MARGIN, before) - MAX_BRAKE_MPS2 * DT * DT / 8 - 1e-9
    if speed > 0:
        assert row[STRONGEST] == 1


JUNCTION_PATH_M = {"through": 20.8, "left": 16.0}
"""Path lengths through the junction, roughly the generated network's (exact values do not
matter to the argument, only that a vehicle occupies the junction until its rear is out)."""


@TABLES
@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_closed_loop_random_driving_is_conflict_free_and_deadlock_free(
    table: tuple[frozenset[int], ...], seed: int
) -> None:
    rng = np.random.default_rng(seed)
    stop = list(rng.uniform(0.0, 100.0, 8))  # at rest at random positions, as at time 0
    speeds = [0.0] * 8
    present = [True] * 8
    crossed = [False] * 8
    clear_after = [JUNCTION_PATH_M[s.movement] + 5.0 + 0.5 for s in SLOTS]
    for _ in range(3000):
        occupying = [present[s] and stop[s] < 0 for s in range(8)]
        for a in range(8):
            for b in table[a]:
                assert not (occupying[a] and occupying[b]), "conflicting vehicles met"
        obstacles = stop_line_obstacles(present, stop, speeds, conflicts=table)
        masks = action_masks(present, speeds, obstacles, DT, VMAX, MIN_GAP, MARGIN)
        for s in range(8):
            if not present[s]:
                continue
            choices = np.flatnonzero(masks[s])
            # Bias towards accelerating so that the run ends in reasonable time.
            action = int(choices[0] if rng.random() < 0.6 else rng.choice(choices))
            assert 0 <= action < N_ACTIONS
            distance, speeds[s] = apply_action(speeds[s], action, DT, VMAX)
            stop[s] -= distance
            if stop[s] < -clear_after[s]:
                present[s], crossed[s] = False, True
        if all(crossed):
            break
    assert all(crossed), f"vehicles left waiting: {[s for s in range(8) if not crossed[s]]}"
