"""The environment over real libsumo: slots, observations, kinematics, collisions, fuel,
determinism and the two APIs."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from cav_core.kinematics import apply_action
from cav_core.layout import SLOTS
from cav_nodes.policies import TeamPolicy
from msgs_schema.actions import N_ACTIONS, NOOP_ACTION
from msgs_schema.observation import OBS_DIM, OBS_FIELDS
from sim_bridge import make_env
from sim_bridge.conflicts import junction_geometry
from sim_bridge.sumo_sim import ODOMETER, ROAD

pytestmark = pytest.mark.sumo
IDX = {name: i for i, name in enumerate(OBS_FIELDS)}


def run_episode(env, policy, seed):
    obs, state = env.reset(seed=seed)
    policy.reset(seed)
    trace = [(np.stack(obs).copy(), state.copy(), np.stack(env.get_avail_actions()))]
    rewards, done, info = [], False, {}
    while not done:
        actions = policy.act(env.get_obs(), env.get_avail_actions(), env.holders)
        reward, terminated, info = env.step(actions)
        rewards.append(reward)
        trace.append((np.stack(env.get_obs()), env.get_state(), np.stack(env.get_avail_actions())))
        done = terminated or info["truncated"]
    return trace, rewards, info["episode"]


def test_env_info_dimensions(make_pymarl_env) -> None:
    env = make_pymarl_env()
    info = env.get_env_info()
    assert info["n_agents"] == 8 and info["n_actions"] == N_ACTIONS == 7
    assert info["obs_shape"] == OBS_DIM == 10 and info["state_shape"] == 80
    assert info["episode_limit"] == 200


def test_same_seed_same_episode_bit_for_bit(make_pymarl_env) -> None:
    env = make_pymarl_env()
    first = run_episode(env, TeamPolicy.build("random"), seed=11)
    second = run_episode(env, TeamPolicy.build("random"), seed=11)
    other = run_episode(env, TeamPolicy.build("random"), seed=12)
    assert len(first[0]) == len(second[0]) == 201
    for (o1, s1, m1), (o2, s2, m2) in zip(first[0], second[0], strict=True):
        assert o1.tobytes() == o2.tobytes() and s1.tobytes() == s2.tobytes()
        assert (m1 == m2).all()
    assert first[1] == second[1]
    assert json.dumps(first[2]) == json.dumps(second[2])
    assert first[1] != other[1]


def test_slots_observations_and_masks(make_pymarl_env) -> None:
    env = make_pymarl_env(density=0.0)
    obs, state = env.reset(seed=3)
    assert state.shape == (80,) and np.array_equal(state, np.concatenate(obs))
    for slot, vid in enumerate(env.holders):
        assert vid is not None, "every lane has a vehicle at time 0"
        vehicle = env.slot_state(slot)
        assert env.sumo.departed_lane[vid] == SLOTS[slot].in_lane
        o = obs[slot]
        assert o[IDX["x"]] == pytest.approx(vehicle.x_m / 100, abs=1e-6)
        assert o[IDX["y"]] == pytest.approx(vehicle.y_m / 100, abs=1e-6)
        assert o[IDX["speed"]] == pytest.approx(vehicle.speed_mps / 15, abs=1e-6)
        assert o[IDX["occupied"]] == 1.0
        assert o[IDX["route_through"]] == (SLOTS[slot].movement == "through")
        gap = min(env.obstacle_gaps_m[slot], 100.0) / 100.0
        assert o[IDX["obstacle_gap"]] == pytest.approx(gap, abs=1e-6)
        assert 0.0 <= o[IDX["obstacle_gap"]] <= 1.0
        # The time-0 vehicles stand on their approach lane: every slot is checked here.
        assert vehicle.road_id == SLOTS[slot].in_edge, (slot, vehicle.road_id)
        assert o[IDX["dist_to_entry"]] == pytest.approx(1 - vehicle.lane_pos_m / 100, abs=1e-6)
        assert o[IDX["in_junction"]] == 0.0
        # On the approach the heading points from the arm towards the centre.
        toward_centre = -np.array([vehicle.x_m, vehicle.y_m])
        toward_centre /= np.linalg.norm(toward_centre)
        heading = np.array([o[IDX["heading_cos"]], o[IDX["heading_sin"]]])
        assert heading @ toward_centre > 0.99
    # With no demand the road empties: every slot becomes empty and shows the empty encoding.
    # (The time-0 vehicles start at rest: ``accelerate`` gets them moving.)
    drive = TeamPolicy.build("accelerate")
    for _ in range(200):
        _, _, info = env.step(drive.act(env.get_obs(), env.get_avail_actions(), env.holders))
        if info["truncated"]:
            break
    empty = [s for s, v in enumerate(env.holders) if v is None]
    assert empty, "with density 0 some slot must be empty after 20 s"
    for slot in empty:
        assert not env.get_obs()[slot].any()
        assert env.get_avail_actions()[slot].tolist() == [0, 0, 0, 1, 0, 0, 0]


def test_slot_passes_to_the_vehicle_behind(make_pymarl_env) -> None:
    env = make_pymarl_env(density=0.0, initial_vehicles_per_lane=2)
    env.reset(seed=0)
    keep = TeamPolicy.build("accelerate")
    seen: list[set[str]] = [set() for _ in range(8)]
    for _ in range(200):
        for slot, vid in enumerate(env.holders):
            if vid is not None:
                seen[slot].add(vid)
                assert env.slot_state(slot).road_id in (SLOTS[slot].in_edge,) or env.slot_state(
                    slot
                ).road_id.startswith(":")
        _, _, info = env.step(keep.act(env.get_obs(), env.get_avail_actions(), env.holders))
        if info["truncated"]:
            break
    assert any(len(s) == 2 for s in seen), "some lane's second vehicle must have taken the slot"
    for slot, vids in enumerate(seen):
        assert all(v.startswith(f"init_{slot}_") for v in vids)


def test_sumo_follows_the_papers_kinematics(make_pymarl_env) -> None:
    env = make_pymarl_env()
    env.reset(seed=5)
    policy = TeamPolicy.build("random")
    policy.reset(5)
    checked = 0
    for _ in range(150):
        actions = policy.act(env.get_obs(), env.get_avail_actions(), env.holders)
        before = {
            vid: (env.slot_state(s).odometer_m, env.slot_state(s).speed_mps, actions[s])
            for s, vid in enumerate(env.holders) if vid is not None
        }
        env.step(actions)
        for slot, vid in enumerate(env.holders):
            if vid in before:
                odometer, speed, action = before[vid]
                distance, new_speed = apply_action(speed, action, 0.1, 15.0)
                state = env.slot_state(slot)
                assert state.speed_mps == pytest.approx(new_speed, abs=1e-9)
                assert state.odometer_m - odometer == pytest.approx(distance, abs=1e-9)
                checked += 1
    assert checked > 500


def test_bad_actions_raise_and_never_reach_sumo(make_pymarl_env) -> None:
    env = make_pymarl_env()
    env.reset(seed=1)
    time_before = env.sumo.time_s
    with pytest.raises(ValueError, match="expected 8 actions"):
        env.step([NOOP_ACTION] * 7)
    with pytest.raises(ValueError, match="agent 2: action 9 is out of range"):
        env.step([NOOP_ACTION, NOOP_ACTION, 9, *[NOOP_ACTION] * 5])
    with pytest.raises(ValueError, match="agent 0"):
        env.step([1.5, *[NOOP_ACTION] * 7])
    masks = env.get_avail_actions()
    # The time-0 vehicles start at rest, so at least their decelerations are unavailable.
    unavailable = [(s, a) for s in range(8) for a in range(7) if not masks[s][a]]
    assert len(unavailable) >= 3, "the test needs unavailable actions after the reset"
    for slot, action in unavailable:
        actions = [int(np.flatnonzero(m)[0]) for m in masks]
        actions[slot] = action
        with pytest.raises(ValueError, match=f"agent {slot}: action {action} .* not available"):
            env.step(actions)
    assert env.sumo.time_s == time_before
    assert [m.tolist() for m in env.get_avail_actions()] == [m.tolist() for m in masks]
    env.step([int(np.flatnonzero(m)[0]) for m in masks])
    assert env.sumo.time_s == pytest.approx(time_before + 0.1)


def test_forced_crossing_conflict_is_a_junction_collision(make_pymarl_env, tmp_path) -> None:
    """Without the safety shield, two CAVs on crossing through paths, placed at the same distance
    from their conflict point at the same speed, meet in the junction: SUMO detects it, both are
    penalised, removed and counted once.

    Southbound lane 0 runs at x = -4.8 and eastbound lane 0 at y = -4.8; the junction edge is at
    +-10.4, so the conflict point is 15.2 m into the junction for ``a`` and 5.6 m for ``b``.
    """
    env = make_pymarl_env(
        density=0.0, initial_vehicles_per_lane=0, road_side="none", sumo_output_dir=tmp_path
    )
    env.reset(seed=0)
    assert env.holders == [None] * 8
    env.sumo.add_vehicle("a", ("n_in", "s_out"), lane=0, pos_m=70.0, speed_mps=10.0)
    env.sumo.add_vehicle("b", ("w_in", "e_out"), lane=0, pos_m=70.0 - 9.6, speed_mps=10.0)
    env.step([NOOP_ACTION] * 8)
    assert env.holders[0] == "a" and env.holders[2] == "b"
    keep, rewards, collided = TeamPolicy.build("keep"), [], []
    for _ in range(60):
        reward, _, info = env.step(keep.act(env.get_obs(), env.get_avail_actions(), env.holders))
        rewards.append(reward)
        if info["collisions"]:
            collided = info["collided_slots"]
            break
    assert collided == [0, 2]
    # Both kept 10 m/s: two speed terms of 10/15 and two collision penalties of 5.
    assert rewards[-1] == pytest.approx(2 * 10 / 15 - 2 * 5.0)
    assert env.holders[0] is None and env.holders[2] is None
    assert env.metrics.collisions == 1 and env.metrics.collided_vehicles == {"a", "b"}
    env.close()
    root = ET.parse(tmp_path / "collisions_seed0.xml").getroot()
    kinds = [(c.get("type"), {c.get("collider"), c.get("victim")}) for c in root.iter("collision")]
    assert kinds == [("junction", {"a", "b"})]


def test_forced_rear_end_is_a_collision(make_pymarl_env) -> None:
    """Without the safety shield, a CAV keeping 12 m/s towards a vehicle stalled at the junction
    exit hits it: the paper's mask forces braking only within 5 m, too late, and the paper's
    0.2 m criterion (or SUMO) fires."""
    env = make_pymarl_env(density=0.0, initial_vehicles_per_lane=0, road_side="none")
    env.reset(seed=0)
    env.sumo.add_vehicle("cav", ("n_in", "s_out"), lane=0, pos_m=80.0, speed_mps=12.0)
    env.sumo.add_vehicle("stalled", ("s_out",), lane=0, pos_m=5.3, speed_mps=0.0)
    env.step([NOOP_ACTION] * 8)
    env.sumo.hold_speed("stalled", 0.0)
    assert env.holders[0] == "cav" and "stalled" not in env.holders
    keep, info = TeamPolicy.build("keep"), {}
    for _ in range(100):
        _, _, info = env.step(keep.act(env.get_obs(), env.get_avail_actions(), env.holders))
        if info["collisions"]:
            break
    assert info["collisions"] == 1 and info["collided_slots"] == [0]
    assert env.metrics.collided_vehicles == {"cav", "stalled"}
    assert "cav" not in env.vehicle_ids and "stalled" not in env.vehicle_ids


@pytest.mark.parametrize("model", ["zones", "box"])
@pytest.mark.parametrize("policy", ["accelerate", "random"])
def test_shield_resolves_the_forced_crossing(make_pymarl_env, policy, model) -> None:
    """The same crossing as above with the road side on: ``a`` (the more urgent) goes first and
    ``b`` gets an obstacle its mask keeps it able to stop short of until ``a`` is out of the way;
    nobody collides and both cross, ``a`` first. Under the box rule the obstacle is ``b``'s stop
    line until ``a`` has left the junction; under the zone rule it is the stop line, or the start
    of their shared zone while ``b`` follows ``a`` into the junction."""
    env = make_pymarl_env(density=0.0, initial_vehicles_per_lane=0, episode_steps=400,
                          road_side=model)
    env.reset(seed=0)
    env.sumo.add_vehicle("a", ("n_in", "s_out"), lane=0, pos_m=70.0, speed_mps=10.0)
    env.sumo.add_vehicle("b", ("w_in", "e_out"), lane=0, pos_m=70.0 - 9.6, speed_mps=10.0)
    env.step([NOOP_ACTION] * 8)
    team = TeamPolicy.build(policy)
    team.reset(0)
    entered: dict[str, int] = {}
    held_b = False
    zone_start = junction_geometry(env.files.net).zones[2][0][0]
    for step in range(399):
        gaps = env.obstacle_gaps_m
        if env.holders[2] == "b" and gaps[2] < math.inf:
            held_b = True
            if model == "box":
                to_line = env.files.in_lane_length_m - env.slot_state(2).lane_pos_m
                assert gaps[2] == pytest.approx(to_line)
            else:  # the front's arc position along b's path, 0 at its stop line
                front = env.sumo.route_offset_m["b"] + env.sumo.raw["b"][ODOMETER] - 100.0
                assert gaps[2] in (pytest.approx(-front), pytest.approx(zone_start - front))
        for vid in ("a", "b"):
            if vid in env.sumo.raw and env.sumo.raw[vid][ROAD].startswith(":"):
                entered.setdefault(vid, step)
        _, _, info = env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
        assert info["collisions"] == 0
        if env.holders[0] is None and env.holders[2] is None:
            break
    assert held_b, "b must have been held while a was granted"
    assert entered["a"] < entered["b"]
    assert env.metrics.collisions == 0 and env.holders[0] is None and env.holders[2] is None


def test_shield_stops_short_of_a_stalled_vehicle(make_pymarl_env) -> None:
    """The forced rear-end above with the shield on: the stopping rule brakes in time and the CAV
    comes to rest at least the margin short of the stalled vehicle."""
    env = make_pymarl_env(density=0.0, initial_vehicles_per_lane=0)
    env.reset(seed=0)
    env.sumo.add_vehicle("cav", ("n_in", "s_out"), lane=0, pos_m=80.0, speed_mps=12.0)
    env.sumo.add_vehicle("stalled", ("s_out",), lane=0, pos_m=5.3, speed_mps=0.0)
    env.step([NOOP_ACTION] * 8)
    env.sumo.hold_speed("stalled", 0.0)
    team = TeamPolicy.build("accelerate")
    for _ in range(150):
        _, _, info = env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
        assert info["collisions"] == 0
    state = env.slot_state(0)
    assert state.speed_mps == 0.0
    assert env.config.stop_margin_m - 1e-6 <= state.front_gap_m < env.config.mask_min_gap_m


def test_shielded_random_traffic_is_collision_free(make_pymarl_env) -> None:
    """Random (masked) actions at the default demand: the shield alone keeps the junction free of
    collisions, where the same actions without it crash."""
    totals = {}
    for shield in (True, False):
        env = make_pymarl_env(road_side="zones" if shield else "none")
        team = TeamPolicy.build("random")
        episodes = [run_episode(env, team, seed)[2] for seed in range(5000, 5008)]
        totals[shield] = sum(episode["collisions"] for episode in episodes)
        env.close()
    assert totals[True] == 0 and totals[False] > 0, totals


def test_fuel_is_ml_per_second_and_plausible(make_pymarl_env) -> None:
    env = make_pymarl_env()
    _, _, summary = run_episode(env, TeamPolicy.build("keep"), seed=2)
    fuel = np.array([f for f in env.metrics.fuel_series if not math.isnan(f)])
    # A petrol passenger car burns roughly 0.2-0.4 ml/s idling and a few ml/s accelerating;
    # mg/s would be ~750x larger.
    assert 0.1 < summary["avg_fuel_ml_s"] < 5.0
    assert fuel.min() > 0.05 and fuel.max() < 15.0
    assert 0.0 < summary["avg_speed_mps"] <= 15.0


def test_sumo_driver_offers_only_the_noop(make_pymarl_env) -> None:
    env = make_pymarl_env(cav_driver="sumo")
    env.reset(seed=4)
    assert all(m.tolist() == [0, 0, 0, 1, 0, 0, 0] for m in env.get_avail_actions())
    with pytest.raises(ValueError, match="not available"):
        env.step([0] + [NOOP_ACTION] * 7)
    _, _, info = env.step([NOOP_ACTION] * 8)
    assert not info["truncated"]


def test_step_after_the_end_needs_a_reset(make_pymarl_env) -> None:
    env = make_pymarl_env(episode_steps=3)
    env.reset(seed=0)
    keep = TeamPolicy.build("keep")
    for _ in range(3):
        actions = keep.act(env.get_obs(), env.get_avail_actions(), env.holders)
        _, terminated, info = env.step(actions)
    assert info["truncated"] and info["episode_limit"] and not terminated
    with pytest.raises(RuntimeError, match="reset"):
        env.step([NOOP_ACTION] * 8)


def test_pettingzoo_parallel_api() -> None:
    from pettingzoo.test import parallel_api_test

    env = make_env(density=150, seed=7)
    try:
        parallel_api_test(env, num_cycles=250)
        obs, _ = env.reset(seed=7)
        assert set(obs) == {f"cav_{i}" for i in range(8)}
        assert obs["cav_0"]["observation"].shape == (10,)
        assert obs["cav_0"]["action_mask"].dtype == np.int8
        # The pymarl environment underneath gives the same values.
        assert np.array_equal(obs["cav_3"]["observation"], env.pymarl.get_obs()[3])
    finally:
        env.close()


def test_make_env_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="sped_limit"):
        make_env(density=150, sped_limit=20)


def test_one_simulation_per_process(make_pymarl_env) -> None:
    first = make_pymarl_env()
    first.reset(seed=0)
    second = make_pymarl_env()
    with pytest.raises(RuntimeError, match="one simulation per process"):
        second.reset(seed=0)
    first.close()
    second.reset(seed=0)
