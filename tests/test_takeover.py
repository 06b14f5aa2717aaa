"""When the road side takes a vehicle over from SUMO (:mod:`cav_core.takeover`), without SUMO."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cav_core.masks import NOOP_ONLY_MASK
from cav_core.shield import CONFLICTS
from cav_core.takeover import committed, take_over
from cav_nodes.policies import TeamPolicy
from msgs_schema.actions import NOOP_ACTION
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from training.rollout import run_episodes

EMPTY = [math.inf] * 8


def test_committed_means_unable_to_stop_or_past_the_line() -> None:
    assert committed(-0.1, 0.0)  # inside the junction
    assert not committed(30.0, 10.0)  # slack 30 - 100/7 = 15.7 m
    assert committed(10.0, 10.0)  # slack 10 - 14.3 < 0
    assert not committed(1.5, 3.0)  # slack 1.5 - 1.29 = 0.21: below the margin, but it stops
    assert committed(1.29, 3.0)  # slack 1.29 - 1.2857 = 4 mm, within the tolerance
    assert not committed(0.0, 0.0)  # at rest on the line: it can stay there


def test_a_cold_start_takes_every_vehicle_over() -> None:
    stop = [10.0, 50.0, 3.0, 80.0, 1.0, 40.0, 60.0, 20.0]
    assert take_over([True] * 8, [False] * 8, stop, [0.0] * 8) == [True] * 8


def test_two_committed_conflicting_vehicles_are_left_to_sumo() -> None:
    # The warm start that crashed the shield (seed 907): west through at 14.7 m/s 22.5 m out,
    # east left at 8.4 m/s 4.1 m out; both committed, and their movements cross.
    occupied = [False, False, True, False, False, False, False, True]
    stop, speeds = list(EMPTY), [0.0] * 8
    stop[2], speeds[2] = 22.5, 14.7
    stop[7], speeds[7] = 4.1, 8.36
    assert 7 in CONFLICTS[2]
    result = take_over(occupied, [False] * 8, stop, speeds)
    assert result[2] is False and result[7] is False
    # A vehicle that can still stop is taken over beside them: the shield will hold it.
    occupied[0], stop[0], speeds[0] = True, 60.0, 10.0
    assert take_over(occupied, [False] * 8, stop, speeds)[0] is True
    # Once the east left has crossed and cleared, the west through is taken over.
    occupied[7] = False
    assert take_over(occupied, [False] * 8, stop, speeds)[2] is True
    # ... but not while it is still clearing the junction.
    assert take_over(occupied, [False] * 8, stop, speeds, clearing_slots=[7])[2] is False


def test_a_committed_vehicle_with_no_conflicting_traffic_is_taken_over() -> None:
    occupied = [True, False, False, False, True, False, False, False]  # opposite throughs
    stop = [5.0, math.inf, math.inf, math.inf, -2.0, math.inf, math.inf, math.inf]
    speeds = [12.0, 0.0, 0.0, 0.0, 9.0, 0.0, 0.0, 0.0]
    assert take_over(occupied, [False] * 8, stop, speeds) == [
        True, False, False, False, True, False, False, False]


@given(
    st.lists(st.booleans(), min_size=8, max_size=8),
    st.lists(st.booleans(), min_size=8, max_size=8),
    st.lists(st.floats(-20.0, 100.0), min_size=8, max_size=8),
    st.lists(st.floats(0.0, 15.0), min_size=8, max_size=8),
    st.lists(st.integers(0, 7), max_size=3),
)
def test_taking_over_never_pairs_two_committed_conflicting_vehicles(
    occupied: list[bool], controlled: list[bool], stop: list[float], speeds: list[float],
    clearing: list[int],
) -> None:
    controlled = [c and o for c, o in zip(controlled, occupied, strict=True)]
    result = take_over(occupied, controlled, stop, speeds, clearing)
    for slot in range(8):
        if not occupied[slot]:
            assert not result[slot]
            continue
        if controlled[slot] or not committed(stop[slot], speeds[slot]):
            assert result[slot]  # kept, or safe to hold
        elif result[slot]:
            # Newly taken over while committed: nothing conflicting is committed or clearing.
            for other in CONFLICTS[slot]:
                assert other not in clearing
                assert not (occupied[other] and committed(stop[other], speeds[other]))


# ------------------------------------------------------------------ on real libsumo
# This module is the box rule's take-over (``road_side=box``); the zone rule checks take-overs
# zone by zone (cav_core.zones, rule 3; tests/test_zones.py, tests/test_zone_road_side.py).
@pytest.mark.sumo
def test_warm_starts_that_crashed_the_shield_are_collision_free() -> None:
    """Seeds whose warm starts crashed before the rule (900-959 at 300 veh/h/lane, ``random``:
    907, 910, 920): SUMO keeps the committed conflicting vehicles until it is safe, and nothing
    collides. The rule bites: on 907 it left vehicles to SUMO for a while."""
    config = EnvConfig.from_kwargs(density=300, warmup_steps=300, warmup_driver="sumo",
                                   road_side="box")
    records = run_episodes(TeamPolicy.build("random"), 1, 907, config)
    records += run_episodes(TeamPolicy.build("random"), 1, 910, config)
    records += run_episodes(TeamPolicy.build("accelerate"), 1, 920, config)
    assert [r["collisions"] for r in records] == [0, 0, 0]
    assert records[0]["deferred_vehicles"] >= 2


@pytest.mark.sumo
def test_a_deferred_slot_offers_only_the_no_op_and_is_driven_by_sumo() -> None:
    env = IntersectionEnv(EnvConfig.from_kwargs(density=300, warmup_steps=300, warmup_driver="sumo",
                                                road_side="box"))
    try:
        env.reset(seed=907)
        deferred = [s for s in range(8) if env.holders[s] and s not in env.policy_slots()]
        assert deferred == [2, 7]  # west through and east left, both unable to stop
        masks = env.get_avail_actions()
        for slot in deferred:
            assert masks[slot].tolist() == NOOP_ONLY_MASK
        keep = TeamPolicy.build("keep")
        steps = 0
        while set(deferred) & {s for s in range(8) if s not in env.policy_slots()}:
            actions = keep.act(env.get_obs(), env.get_avail_actions(), env.holders)
            assert [actions[s] for s in deferred] == [NOOP_ACTION] * len(deferred)
            _, _, info = env.step(actions)
            assert info["collisions"] == 0
            steps += 1
            assert steps < 200, "the deferred vehicles were never taken over or released"
    finally:
        env.close()


@pytest.mark.sumo
def test_congested_continuous_traffic_stays_collision_free() -> None:
    """Ten minutes of continuous traffic at 300 veh/h/lane after a warm start, driven by
    ``random`` (the queue grows, vehicles take their slots at every speed): no collision, and
    the road side did leave vehicles to SUMO on the way (the rule was exercised)."""
    config = EnvConfig.from_kwargs(density=300, warmup_steps=300, episode_steps=6000,
                                   warmup_driver="sumo",
                                   road_side="box")
    record = run_episodes(TeamPolicy.build("random"), 1, 907, config)[0]
    assert record["collisions"] == 0
    assert record["deferred_vehicles"] >= 1
    assert record["queue_end_veh"] > 0
