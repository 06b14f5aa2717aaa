"""The V2X observation in process: layout, spec, the pure entries and the environment's rows."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from cav_core.observe import v2x_entries
from cav_core.shield import CONFLICTS, JunctionState, junction_state
from cav_core.spec import CavSpec, SpecError
from cav_core.zones import MAX_WAIT_S
from cav_nodes.agent_net import AgentNetConfig, untrained_network
from cav_nodes.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cav_nodes.policies import TeamPolicy, policy_needs
from msgs_schema.observation import (
    OBS_FIELDS,
    OBS_VERSION,
    V2X_OBS_FIELDS,
    V2X_OBS_VERSION,
    obs_mode_of,
)
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig, configure_env
from sim_bridge.env import IntersectionEnv
from sim_bridge.scenario import generate
from stack.run_setup import set_up_run
from training.rollout import run_episodes

SPEC = CavSpec(junction_entry_m=10.4, **CavSpec.layout_fields("v2x"))


def test_layouts_are_versioned_and_the_paper_layout_is_the_prefix() -> None:
    assert len(V2X_OBS_FIELDS) == 49 and V2X_OBS_FIELDS[:10] == OBS_FIELDS
    assert obs_mode_of(OBS_FIELDS, OBS_VERSION) == "paper"
    assert obs_mode_of(V2X_OBS_FIELDS, V2X_OBS_VERSION) == "v2x"
    assert SPEC.obs_mode == "v2x" and SPEC.obs_dim == 49
    assert CavSpec.from_json(SPEC.to_json()) == SPEC
    with pytest.raises(SpecError, match="unknown observation layout"):
        CavSpec(junction_entry_m=10.4, obs_fields=V2X_OBS_FIELDS, obs_version=V2X_OBS_VERSION + 1)
    with pytest.raises(SpecError, match="unknown observation layout"):  # the 48-entry layout
        CavSpec(junction_entry_m=10.4, obs_fields=V2X_OBS_FIELDS[:-1], obs_version=1)
    with pytest.raises(SpecError, match="unknown observation mode"):
        CavSpec.layout_fields("telepathy")


def test_v2x_entries_follow_the_layout() -> None:
    # Slot 0 (north through); slot 2 (west through) approaches 30 m out at 10 m/s, granted;
    # slot 7 (east left) is inside the junction. Two released vehicles still clear from slot 6.
    peers: list[tuple[float, float, float] | None] = [None] * 8
    peers[0] = (-1.6, 50.0, 5.0)
    peers[2] = (-40.4, -1.6, 10.0)
    peers[7] = (3.0, 1.6, 4.0)
    junction = JunctionState(
        obstacles=[math.inf] * 8,
        granted=[False, False, True, False, False, False, False, False],
        inside=[False] * 7 + [True],
        rank=[1, -1, 0, -1, -1, -1, -1, -1],
        clearing_conflicts=[2, 0, 0, 0, 0, 0, 0, 0],
    )
    entries = v2x_entries(SPEC, 0, peers, junction)
    assert len(entries) == 39
    names = V2X_OBS_FIELDS[10:]
    value = dict(zip(names, entries, strict=True))
    assert value["v2v_2_present"] == 1.0  # slot 2 is two slots on
    assert value["v2v_2_to_line"] == pytest.approx(0.30)  # 40.4 - 10.4 = 30 m, / 100
    assert value["v2v_2_speed"] == pytest.approx(10.0 / 15.0)
    assert value["v2v_2_granted"] == 1.0 and value["v2v_2_inside"] == 0.0
    assert value["v2v_7_present"] == 1.0 and value["v2v_7_inside"] == 1.0
    assert value["v2v_7_to_line"] < 0  # inside the junction
    assert value["v2v_1_present"] == 0.0 and value["v2v_1_speed"] == 0.0
    assert value["v2i_granted"] == 0.0 and value["v2i_rank"] == pytest.approx(1 / 8)
    assert value["v2i_clearing"] == pytest.approx(2 / 8)
    assert value["v2i_zone_wait"] == 0.0  # the box rule knows no zone waits
    zoned = dataclasses.replace(junction, zone_wait_s=[2.5] + [0.0] * 7)
    value = dict(zip(names, v2x_entries(SPEC, 0, peers, zoned), strict=True))
    assert value["v2i_zone_wait"] == pytest.approx(2.5 / MAX_WAIT_S)


def test_junction_state_reports_the_shields_decisions() -> None:
    occupied = [True, False, True, False, False, False, False, True]
    stop = [30.0, math.inf, 20.0, math.inf, math.inf, math.inf, math.inf, 15.0]
    speeds = [10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    state = junction_state(occupied, stop, speeds, clearing_slots=[4], sumo_driven=[7])
    assert state.inside[7] and state.rank[7] == -1  # left to SUMO: it holds the junction
    assert state.rank[0] == 0 and state.rank[2] == 1  # slack 15.7 before 20
    # Slot 0 conflicts with 7 (inside) under the conservative table: held; slot 2 too.
    assert not state.granted[0] and state.obstacles[0] == 30.0
    assert state.clearing_conflicts[2] == int(4 in CONFLICTS[2])


@pytest.mark.sumo
def test_environment_v2x_rows_extend_the_paper_rows_bit_for_bit() -> None:
    """Same seed, same actions: the v2x rows start with the paper rows, and their V2V entries
    are those of the other slots' own readings."""
    paper = IntersectionEnv(EnvConfig.from_kwargs(density=300, warmup_steps=100))
    try:
        paper.reset(seed=901)
        rows = []
        team = TeamPolicy.build("accelerate")
        for _ in range(40):
            rows.append(np.array(paper.get_obs()))
            paper.step(team.act(paper.get_obs(), paper.get_avail_actions(), paper.holders))
    finally:
        paper.close()
    env = IntersectionEnv(EnvConfig.from_kwargs(density=300, warmup_steps=100, obs="v2x"))
    try:
        env.reset(seed=901)
        assert env.get_obs_size() == 49 and env.get_state().shape == (8 * 49,)
        seen_peer = False
        for step in range(40):
            obs = np.array(env.get_obs())
            assert obs.shape == (8, 49)
            assert np.array_equal(obs[:, :10], rows[step])
            readings = env.readings
            for slot, reading in enumerate(readings):
                if reading is None:
                    assert not obs[slot].any()
                    continue
                peers = [(r.x_m, r.y_m, r.speed_mps) if r is not None else None for r in readings]
                expected = v2x_entries(env.spec, slot, peers, env.junction)
                assert np.array_equal(obs[slot, 10:], np.array(expected, dtype=np.float32))
                seen_peer |= bool(obs[slot, 10:45:5].any())
            env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
        assert seen_peer
    finally:
        env.close()


@pytest.mark.sumo
def test_a_v2x_checkpoint_brings_its_observation_mode(tmp_path) -> None:
    """``--policy <checkpoint>`` runs with the layout it was trained with; asking for another
    is refused by name, and a paper network cannot load into a v2x scenario."""
    config = EnvConfig.from_kwargs(obs="v2x")
    spec = spec_for(config, generate(config.scenario))
    folder = save_checkpoint(tmp_path / "v2x", untrained_network(0, AgentNetConfig(obs_dim=49)),
                             None, variant="qmix", steps=1, seed=0, spec=spec)
    needs = policy_needs(str(folder))
    assert needs.scenario_overrides == {"obs": "v2x"}
    assert configure_env(EnvConfig(), needs).obs == "v2x"
    with pytest.raises(ValueError, match="obs='paper' contradicts"):
        configure_env(EnvConfig(), needs, {"obs": "paper"})
    assert load_checkpoint(folder, spec=spec).agent.config.obs_dim == 49
    paper = spec_for(EnvConfig(), generate(EnvConfig().scenario))
    with pytest.raises(CheckpointError, match="obs=v2x, the scenario has obs=paper"):
        load_checkpoint(folder, spec=paper)
    records = run_episodes(TeamPolicy.build(str(folder), spec=spec), 1, 3,
                           EnvConfig.from_kwargs(obs="v2x", episode_steps=30))
    assert records[0]["steps"] == 30


def test_v2x_is_refused_without_a_road_side_and_its_policy_named(tmp_path: Path) -> None:
    """``obs=v2x`` carries the road side's decisions: with ``road_side=none`` there are none,
    so the config is refused naming both fields, and a ``v2x`` checkpoint asked to run without a
    road side is refused naming the policy (before anything starts). ``obs=v2v`` runs there."""
    with pytest.raises(ValueError, match=r"obs='v2x' is invalid.*road_side=none.*obs=v2v"):
        EnvConfig.from_kwargs(obs="v2x", road_side="none")
    assert EnvConfig.from_kwargs(obs="v2v", road_side="none").obs == "v2v"
    spec = spec_for(EnvConfig.from_kwargs(obs="v2x"), generate(EnvConfig().scenario))
    folder = save_checkpoint(tmp_path / "v2x", untrained_network(0, AgentNetConfig(obs_dim=49)),
                             None, variant="qmix", steps=1, seed=0, spec=spec)
    needs = policy_needs(str(folder))
    with pytest.raises(ValueError, match=r"policy .*v2x.* cannot run in this scenario.*obs=v2v"):
        configure_env(EnvConfig.from_kwargs(road_side="none"), needs)


@pytest.mark.sumo
def test_a_v2v_network_trained_without_a_road_side_runs_under_one_as_a_net(tmp_path: Path) -> None:
    """The ``v2v`` observation does not depend on the road side, so a network trained with
    ``road_side=none`` loads under the zone road side, and the run reports how often the road
    side changed its action (``intervention_share``, the net's share of its decisions)."""
    bare = EnvConfig.from_kwargs(obs="v2v", road_side="none")
    spec = spec_for(bare, generate(bare.scenario))
    folder = save_checkpoint(tmp_path / "v2v", untrained_network(0, AgentNetConfig(obs_dim=90)),
                             None, variant="qmix", steps=1, seed=0, spec=spec)
    run = set_up_run(str(folder), 150.0, {"episode_steps": 60}, prog=None)
    assert run.config.road_side == "zones" and run.config.obs == "v2v"
    assert run.load_spec.stop_margin_m is None  # loaded as trained (shield_load_spec)
    records = run_episodes(run.team, 1, 1000, run.config)
    assert records[0]["steps"] == 60
    assert 0.0 <= records[0]["intervention_share"] <= 1.0
