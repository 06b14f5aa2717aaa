"""The ``v2v`` observation (issue 32): the junction map a CAV carries, its arc coordinate
against SUMO's, the entries against a hand computation on a recorded state, and the spec that
carries the map."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cav_core.junction_map import JunctionMap
from cav_core.layout import SLOTS
from cav_core.observe import stop_line_distance_m
from cav_core.spec import CavSpec, SpecError
from cav_core.v2v import committed, v2v_entries
from msgs_schema.observation import V2V_OBS_FIELDS, V2V_PEER_FIELDS
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig
from sim_bridge.scenario import generate

N = 8


def _spec(**values) -> CavSpec:
    config = EnvConfig.from_kwargs(obs="v2v", **values)
    return spec_for(config, generate(config.scenario))


def test_the_layout_and_the_spec_that_carries_the_map() -> None:
    assert len(V2V_OBS_FIELDS) == 10 + 7 * len(V2V_PEER_FIELDS) + 3 == 90
    assert not any("v2i" in name or "granted" in name for name in V2V_OBS_FIELDS)
    spec = _spec(road_side="none")
    assert spec.obs_mode == "v2v" and spec.junction_map is not None
    again = CavSpec.from_json(spec.to_json())
    assert again == spec and again.junction_map == spec.junction_map
    # a spec written before the field existed reads as carrying no map
    old = json.loads(spec_for(EnvConfig(), generate(EnvConfig().scenario)).to_json())
    del old["junction_map"]
    assert CavSpec.from_dict(old).junction_map is None
    # a v2v spec without its map, or with a broken one, is refused naming the field
    broken = json.loads(spec.to_json())
    broken["junction_map"] = None
    with pytest.raises(SpecError, match="junction_map"):
        CavSpec.from_dict(broken)
    broken["junction_map"] = {"paths": []}
    with pytest.raises(SpecError, match="junction map"):
        CavSpec.from_dict(broken)


def test_the_overpass_junction_has_no_v2v_map() -> None:
    with pytest.raises(ValueError, match="overpass"):
        _spec(junction_type="overpass")


@pytest.mark.sumo
def test_the_maps_arc_coordinate_is_sumos_within_a_centimetre(make_pymarl_env) -> None:
    """Under the zone road side at 300 veh/h/lane, every slot vehicle's ``u`` from its
    odometry's position equals the road side's own (SUMO's odometer) within 1 cm, on the
    incoming lanes, inside the junction and on the exit lanes."""
    from cav_nodes.policies import TeamPolicy
    from sim_bridge.sumo_sim import ODOMETER

    env = make_pymarl_env(road_side="zones", density=300, obs="v2v")
    junction_map = env.spec.junction_map
    team = TeamPolicy.build("accelerate", spec=env.spec)
    worst, arcs = 0.0, []
    for seed in (3, 4):
        env.reset(seed=seed)
        team.reset(seed)
        while not env.done:
            sim, road_side = env._sim, env.road_side
            for slot, v in enumerate(env._sensed):
                if v is None:
                    continue
                u = sim.route_offset_m[v[0]] + sim.raw[v[0]][ODOMETER] - road_side.approach_m[slot]
                worst = max(worst, abs(junction_map.arc_of(slot, v[1], v[2]) - u))
                arcs.append(u)
            env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
    assert worst < 0.01
    assert min(arcs) < -50.0 and max(arcs) > max(junction_map.paths[s].internal_length_m
                                                  for s in range(N)) - 1.0


@pytest.mark.sumo
def test_entries_equal_a_hand_computation_on_a_recorded_state(make_pymarl_env) -> None:
    """A state of a dense episode with no road side, recorded from the environment: every
    peer's entries computed here by hand from the positions, the map's zones and the layout's
    definitions; ``to_line`` also against the axis distance on the straight incoming lanes."""
    from cav_nodes.policies import TeamPolicy

    env = make_pymarl_env(road_side="none", density=300, obs="v2v")
    spec = env.spec
    junction_map = spec.junction_map
    team = TeamPolicy.build("accelerate", spec=spec)
    env.reset(seed=7)
    team.reset(7)
    checked_conflicts = checked_cleared = 0
    empty_seen = False
    for _ in range(120):
        env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
        if env.done:
            break
        peers = [(v[1], v[2], v[5]) if v is not None else None for v in env._sensed]
        obs = np.asarray(env.get_obs())
        for slot in range(N):
            entries = v2v_entries(spec, slot, peers)
            np.testing.assert_array_equal(obs[slot, 10:], np.float32(entries))
            if peers[slot] is None:  # an empty slot hears its peers; nothing about itself
                assert not obs[slot, :10].any() and entries[-3:] == (0.0, 0.0, 0.0)
                assert all(entries[(k - 1) * 11 + 6] == 0.0 for k in range(1, N))
                empty_seen = True
                continue
            own_u = junction_map.arc_of(slot, *peers[slot][:2])
            for k in range(1, N):
                other = (slot + k) % N
                row = dict(zip(V2V_PEER_FIELDS, entries[(k - 1) * 11: k * 11], strict=True))
                if peers[other] is None:
                    assert set(row.values()) == {0.0}
                    continue
                x, y, v = peers[other]
                u = junction_map.arc_of(other, x, y)
                assert row["present"] == 1.0 and row["speed"] == v / 15.0
                assert row["to_line"] == max(-1.0, min(1.0, -u / 100.0))
                if u < -1.0:  # on the straight incoming lane: the axis distance
                    axis = stop_line_distance_m(other, x, y, spec.junction_entry_m)
                    assert row["to_line"] * 100.0 == pytest.approx(axis, abs=0.01)
                zone_peer = junction_map.zone(other, slot)
                zone_own = junction_map.zone(slot, other)
                if zone_peer is None:
                    assert row["conflicts"] == row["peer_to_zone"] == row["own_to_zone"] == 0.0
                else:
                    checked_conflicts += 1
                    assert row["conflicts"] == 1.0
                    assert row["peer_to_zone"] == max(-1.0, min(1.0, (zone_peer[0] - u) / 100.0))
                    assert row["own_to_zone"] == max(-1.0, min(1.0, (zone_own[0] - own_u) / 100))
                    cleared = u - 5.0 > zone_peer[1]
                    assert row["peer_cleared"] == float(cleared)
                    checked_cleared += cleared
                hold = junction_map.table.hold_point_m[other]
                can_stop = hold - u - v * v / (2 * 3.5) >= 0.01 or v == 0.0
                assert row["committed"] == float(u > hold or not can_stop)
                movement = SLOTS[other].movement
                assert (row["through"], row["left"], row["right"]) == (
                    float(movement == "through"), float(movement == "left"), 0.0)
            assert entries[-3] == max(-1.0, min(1.0, -own_u / 100.0))
            assert entries[-2] == float(committed(junction_map, slot, own_u, peers[slot][2]))
    assert checked_conflicts > 100 and checked_cleared > 0 and empty_seen


def test_entries_refuse_a_spec_without_a_map() -> None:
    spec = _spec()
    paper = CavSpec(junction_entry_m=10.4)
    with pytest.raises(ValueError, match="junction map"):
        v2v_entries(paper, 0, [(0.0, -50.0, 5.0)] + [None] * 7)
    assert isinstance(spec.junction_map, JunctionMap)
