"""``v2v-fcfs`` (:mod:`cav_core.v2v_rule`): every CAV runs the zone rule on what it hears; the
copies decide the same, and the team crosses without a road side."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cav_core.v2v_rule import SlotReading, V2vZoneRule, read_v2v
from cav_nodes.policies import TeamPolicy
from msgs_schema.actions import ACCELERATIONS_MPS2
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig
from sim_bridge.scenario import generate

N = 8


def _spec():
    config = EnvConfig.from_kwargs(obs="v2v", road_side="none")
    return spec_for(config, generate(config.scenario))


def test_the_rule_refuses_a_spec_without_a_map() -> None:
    from cav_core.spec import CavSpec

    with pytest.raises(ValueError, match="junction map"):
        V2vZoneRule(CavSpec(junction_entry_m=10.4))
    with pytest.raises(ValueError, match="v2v"):
        TeamPolicy.build("v2v-fcfs", spec=CavSpec(junction_entry_m=10.4))


def test_a_vehicle_that_leaves_its_slot_is_guarded_until_it_has_cleared() -> None:
    spec = _spec()
    rule = V2vZoneRule(spec)
    table = spec.junction_map.table
    inside = table.last_zone_end_m[0]  # the front at the last zone's end: the rear still in it
    rule.observe([SlotReading(inside, 10.0)] + [None] * 7)
    assert rule.vehicle_id(0) == "0/1"
    rule.observe([None] * 8)  # gone from the slot (released at its exit edge)
    assert "0/1" in rule.ghosts
    steps = 0
    while "0/1" in rule.ghosts:
        rule.observe([None] * 8)
        steps += 1
    # extrapolated at 10 m/s, its rear clears the zone end after the vehicle length
    assert steps == pytest.approx(table.vehicle_length_m / (10.0 * 0.1), abs=2)
    rule.observe([SlotReading(-80.0, 8.0)] + [None] * 7)
    assert rule.vehicle_id(0) == "0/2"  # the next vehicle of the slot


def test_a_larger_margin_is_never_bolder() -> None:
    # Two conflicting vehicles approaching at speed: at each state the more cautious copy of
    # the rule picks an action no stronger than the default one, and at some state a weaker one.
    spec = _spec()
    with pytest.raises(ValueError, match="margin_m"):
        V2vZoneRule(spec, margin_m=-1.0)
    assert V2vZoneRule(spec).margin_m == 1.0  # no road side: STOP_MARGIN_M
    mask = [1] * 7
    weaker = 0
    for u in np.linspace(-60.0, -5.0, 23):
        readings = [SlotReading(float(u), 12.0)] + [None] * 7
        readings[2] = SlotReading(float(u) + 3.0, 12.0)
        actions = []
        for margin in (None, 10.0):
            rule = V2vZoneRule(spec, margin_m=margin)
            rule.observe(readings)
            actions.append(rule.action(0, readings[0], mask, leader_m=float(-u)))
        assert ACCELERATIONS_MPS2[actions[1]] <= ACCELERATIONS_MPS2[actions[0]]
        weaker += ACCELERATIONS_MPS2[actions[1]] < ACCELERATIONS_MPS2[actions[0]]
    assert weaker > 0


@pytest.mark.sumo
def test_every_cavs_copy_decides_the_same_and_nobody_collides(make_pymarl_env) -> None:
    """Without a road side at 300 veh/h/lane: at every step the 8 copies of the rule (one per
    CAV, each fed its own observation, empty slots included) hold the same order and give the
    same obstacles; every observation decodes to the same vehicles; no collision on these
    development seeds."""
    env = make_pymarl_env(road_side="none", density=300, obs="v2v")
    team = TeamPolicy.build("v2v-fcfs", spec=env.spec)
    rules = [agent.rule for agent in team.agents]
    collisions = steps = 0
    for seed in (1001, 1002):
        env.reset(seed=seed)
        team.reset(seed)
        while not env.done:
            obs = np.asarray(env.get_obs())
            decoded = [read_v2v(obs[s], s, env.spec) for s in range(N)]
            present = [d for d, vid in zip(decoded, env.holders, strict=True) if vid is not None]
            assert all(d == present[0] for d in present)
            env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
            orders = {r.order for r in rules}
            assert len(orders) == 1 and rules[0].order
            obstacles = {tuple(sorted(r.decision.obstacle_m.items())) for r in rules}
            assert len(obstacles) == 1
            steps += 1
        collisions += env.metrics.collisions
    assert steps == 400 and collisions == 0


@pytest.mark.sumo
def test_the_margin_sweep_runs_the_rule_at_each_margin(tmp_path) -> None:
    from experiments.rule_margin import main

    out = tmp_path / "sweep.json"
    assert main(["--margins", "1,10", "--densities", "150", "--episodes", "2", "--out",
                 str(out)]) == 0
    cells = json.loads(out.read_text())["cells"]
    assert [(c["margin_m"], c["density"], c["seeds"]) for c in cells] == [
        (1.0, 150.0, [1000, 1001]), (10.0, 150.0, [1000, 1001])]
    assert all(c["speed_mps"]["mean"] > 0 and c["collisions"] >= 0 for c in cells)
    assert main(["--seed", "1000000000"]) == 2  # the training stream is refused
