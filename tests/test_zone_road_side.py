"""The zone road side in the environment, on real libsumo: safe for any policy, vehicles of
conflicting movements really share the junction, congested continuous traffic keeps flowing, and
the box rule stays selectable."""

from __future__ import annotations

import numpy as np
import pytest

from msgs_schema.actions import ACCELERATIONS_MPS2
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from sim_bridge.road_side import ZoneRoadSide
from sim_bridge.sumo_sim import ODOMETER, SPEED


def greedy(masks: list[np.ndarray]) -> list[int]:
    return [int(max(np.flatnonzero(m), key=lambda i: ACCELERATIONS_MPS2[i])) for m in masks]


def shared_box_pairs(env: IntersectionEnv) -> int:
    """Pairs of participants of conflicting movements that are both past their stop lines and not
    yet clear of every zone: what the box rule never allows."""
    side = env.road_side
    assert isinstance(side, ZoneRoadSide) and env.zone_decision is not None
    table = side.table
    raw, offsets, approach = env.sumo.raw, env.sumo.route_offset_m, side.approach_m
    inside = []
    for slot, vid in enumerate(env.holders):
        if vid is not None:
            inside.append((slot, offsets[vid] + raw[vid][ODOMETER] - approach[slot]))
    for vid, slot in side.clearing.items():
        if vid in raw:
            inside.append((slot, offsets[vid] + raw[vid][ODOMETER] - approach[slot]))
    inside = [(slot, u) for slot, u in inside if u > 0.0]
    return sum(
        1
        for k, (a, _) in enumerate(inside)
        for b, _ in inside[k + 1:]
        if table.zones[a][b] is not None
    )


@pytest.mark.parametrize("density", [150.0, 300.0])
def test_random_policy_is_collision_free_and_conflicting_vehicles_share_the_box(
    density: float,
) -> None:
    env = IntersectionEnv(EnvConfig.from_kwargs(density=density, warmup_steps=300))
    rng = np.random.default_rng(int(density))
    shared = collisions = 0
    try:
        for seed in range(7000, 7008):
            env.reset(seed=seed)
            while not env.done:
                actions = [int(rng.choice(np.flatnonzero(m))) for m in env.get_avail_actions()]
                _, _, info = env.step(actions)
                collisions += info["collisions"]
                shared += shared_box_pairs(env)
    finally:
        env.close()
    assert collisions == 0
    assert shared > 0  # the rule does let conflicting vehicles into the junction together


def test_congested_continuous_traffic_keeps_being_served() -> None:
    """Twenty minutes at 300 veh/h/lane after a warm-up, every CAV as fast as the mask allows:
    no collision, the demand served (no deadlock, no growing queue), and at every moment some
    vehicle in or near the junction moves."""
    steps = 12000
    env = IntersectionEnv(EnvConfig.from_kwargs(
        density=300.0, warmup_steps=600, episode_steps=steps, demand_duration_s=1300.0
    ))
    longest_standstill = standstill = 0
    try:
        env.reset(seed=7100)
        while not env.done:
            _, _, info = env.step(greedy(env.get_avail_actions()))
            assert info["collisions"] == 0
            speeds = [env._sim.raw[v][SPEED] for v in env.holders if v is not None]
            standstill = standstill + 1 if speeds and max(speeds) < 0.1 else 0
            longest_standstill = max(longest_standstill, standstill)
        record = info["episode"]
    finally:
        env.close()
    assert record["collisions"] == 0
    assert record["served_share"] >= 0.95, record["served_share"]
    assert record["avg_speed_mps"] > 7.0, record["avg_speed_mps"]
    assert longest_standstill < 100  # never 10 s with every slot vehicle at rest


def test_box_rule_stays_selectable_and_holds_at_the_stop_line() -> None:
    env = IntersectionEnv(EnvConfig.from_kwargs(density=300.0, warmup_steps=300,
                                                road_side="box"))
    try:
        env.reset(seed=7200)
        held = 0
        while not env.done:
            env.step(greedy(env.get_avail_actions()))
            assert env.zone_decision is None
            junction = env.junction
            assert junction is not None and junction.zone_wait_s == []
            held += sum(1 for g, o in zip(junction.granted, junction.obstacles, strict=True)
                        if not g and o != float("inf"))
    finally:
        env.close()
    assert held > 0


def test_overpass_limit_has_no_zones_and_keeps_the_turn_speed() -> None:
    env = IntersectionEnv(EnvConfig.from_kwargs(density=300.0, warmup_steps=300,
                                                junction_type="overpass"))
    try:
        env.reset(seed=7300)
        while not env.done:
            _, _, info = env.step(greedy(env.get_avail_actions()))
            decision = env.zone_decision
            assert decision is not None and not decision.blocker and not decision.held
        assert info["episode"]["collisions"] == 0
        assert env.spec.junction_speed_mps[1] < env.spec.v_max_mps
    finally:
        env.close()
