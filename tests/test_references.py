"""The reference policies ``signal`` (an actuated traffic light) and ``overpass`` (crossing
vehicles do not interact), beside ``sumo`` (the priority junction): their scenarios, what the
policies ask of the environment, and short real episodes."""

from __future__ import annotations

import itertools
import subprocess
import xml.etree.ElementTree as ET

import libsumo
import pytest

from cav_core.layout import SLOT_BY_LANE, SLOTS
from cav_nodes.policies import (
    BASELINE_POLICIES,
    POLICIES,
    REFERENCE_POLICIES,
    TeamPolicy,
    policy_class,
)
from sim_bridge.config import EnvConfig, ScenarioConfig, configure_env, parse_overrides
from sim_bridge.env import IntersectionEnv
from sim_bridge.scenario import generate, sumo_binary
from training.rollout import run_episodes

SEEDS = 900
"""First seed of these checks (seeds from 5000 on are held out for the reported evaluations)."""


def _sumocfg_options(path) -> dict[str, str | None]:
    root = ET.parse(path).getroot()
    return {e.tag: e.get("value") for section in root for e in section}


def _junction(net_path):
    root = ET.parse(net_path).getroot()
    return root, next(j for j in root.iter("junction") if j.get("id") == "C")


# ------------------------------------------------------------------ no SUMO
def test_reference_names_and_what_they_ask_of_the_environment() -> None:
    assert REFERENCE_POLICIES == ("sumo", "signal", "overpass")
    for name in ("sumo", "signal", "overpass", "random", "keep", "accelerate", "untrained",
                 "default"):
        assert name in POLICIES
    assert set(REFERENCE_POLICIES) <= set(BASELINE_POLICIES)
    expected = {"sumo": {}, "signal": {"junction_type": "traffic_light"},
                "overpass": {"junction_type": "overpass"}, "random": {}, "keep": {},
                "accelerate": {}, "untrained": {}}
    for name, overrides in expected.items():
        team = TeamPolicy.build(name)
        assert team.name.startswith(name)
        assert team.scenario_overrides == overrides
        assert team.cav_driver == ("sumo" if name in REFERENCE_POLICIES else "policy")
        assert policy_class(name).scenario_overrides == overrides
        assert policy_class(name).cav_driver == team.cav_driver


def test_configure_env_applies_the_policy_and_refuses_a_contradiction() -> None:
    base = EnvConfig.from_kwargs(density=300, warmup_steps=5)
    signal = configure_env(base, TeamPolicy.build("signal"))
    assert signal.cav_driver == "sumo" and signal.scenario.junction_type == "traffic_light"
    assert signal.scenario.density_veh_h_lane == 300 and signal.warmup_steps == 5
    overpass = configure_env(base, policy_class("overpass"))
    assert overpass.scenario.junction_type == "overpass"
    keep = configure_env(EnvConfig(cav_driver="sumo"), TeamPolicy.build("keep"))
    assert keep == EnvConfig()  # the policy's own driver replaces a config's
    # Agreeing settings pass, contradicting ones raise naming the field and the policy.
    requested = parse_overrides(["junction_type=traffic_light"])
    assert configure_env(EnvConfig.from_kwargs(cav_driver="sumo", **requested),
                         policy_class("signal"), requested) == configure_env(
        EnvConfig(), policy_class("signal"))
    # A policy may not drive the CAVs at a signal or an overpass: SUMO drives the references.
    with pytest.raises(ValueError, match="only at an unsignalised junction"):
        EnvConfig.from_kwargs(**requested)
    requested = parse_overrides(["junction_type=priority"])  # the default, but set explicitly
    with pytest.raises(ValueError, match=r"junction_type='priority' contradicts policy 'signal'"):
        configure_env(EnvConfig.from_kwargs(**requested), policy_class("signal"), requested)
    with pytest.raises(ValueError, match="junction_type='allway_stop' contradicts"):
        configure_env(EnvConfig.from_kwargs(junction_type="allway_stop"),
                      TeamPolicy.build("overpass"))
    with pytest.raises(ValueError, match="cav_driver='policy' contradicts policy 'overpass'"):
        configure_env(EnvConfig(), policy_class("overpass"), {"cav_driver": "policy"})
    # The other policies leave the junction alone, whatever it is.
    allway = EnvConfig.from_kwargs(junction_type="allway_stop")
    assert configure_env(allway, policy_class("sumo")).scenario.junction_type == "allway_stop"


# ------------------------------------------------------------------ generated files
@pytest.mark.sumo
def test_default_and_overpass_junction_collision_checks() -> None:
    default = generate(ScenarioConfig())
    assert _sumocfg_options(default.sumocfg)["collision.check-junctions"] == "true"
    assert _junction(default.net)[1].get("type") == "priority"
    overpass = generate(ScenarioConfig(junction_type="overpass"))
    assert _sumocfg_options(overpass.sumocfg)["collision.check-junctions"] == "false"
    _, junction = _junction(overpass.net)
    assert junction.get("type") == "unregulated"
    assert junction.findall("request") == []  # no link waits for another
    for files in (default, overpass, generate(ScenarioConfig(junction_type="traffic_light"))):
        # What sumo-gui -c shows runs in the sumo binary.
        proc = subprocess.run(
            [str(sumo_binary("sumo")), "-c", str(files.sumocfg), "--end", "10", "--seed", "1"],
            capture_output=True, text=True, timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        assert files.junction_entry_m == default.junction_entry_m
        assert files.in_lane_length_m == default.in_lane_length_m


@pytest.mark.sumo
def test_signal_runs_an_actuated_programme_serving_every_slot_without_conflicting_greens() -> None:
    files = generate(ScenarioConfig(junction_type="traffic_light"))
    root, junction = _junction(files.net)
    assert junction.get("type") == "traffic_light"
    logics = [t for t in root.iter("tlLogic") if t.get("id") == "C"]
    assert len(logics) == 1 and logics[0].get("type") == "actuated"
    states = [p.get("state", "") for p in logics[0].iter("phase")]
    # Link index -> slot: every incoming lane has one link, the tls index follows incLanes.
    inc_lanes = junction.get("incLanes", "").split()
    tl_index = {c.get("from", "") + "_" + c.get("fromLane", ""): int(c.get("linkIndex", "-1"))
                for c in root.iter("connection") if c.get("tl") == "C"}
    assert [tl_index[lane] for lane in inc_lanes] == list(range(len(SLOTS)))
    slot_of_link = [SLOT_BY_LANE[lane] for lane in inc_lanes]
    # foes row i: rightmost bit is link 0.
    requests = sorted(junction.findall("request"), key=lambda r: int(r.get("index", "-1")))
    foes = [[bit == "1" for bit in reversed(r.get("foes", ""))] for r in requests]
    assert len(foes) == len(SLOTS) and all(len(row) == len(SLOTS) for row in foes)
    assert any(any(row) for row in foes)
    assert all(len(state) == len(SLOTS) for state in states)
    for link in range(len(SLOTS)):
        assert any(state[link] in "Gg" for state in states), f"slot {slot_of_link[link]} starved"
    for state in states:
        for i, j in itertools.combinations(range(len(SLOTS)), 2):
            if foes[i][j] or foes[j][i]:
                assert not (state[i] == "G" and state[j] == "G"), (state, i, j)
    # libsumo runs it as an actuated programme (TRAFFICLIGHT_TYPE_ACTUATED = 3).
    env = IntersectionEnv(configure_env(EnvConfig(), policy_class("signal")))
    try:
        env.reset(seed=SEEDS)
        (logic,) = libsumo.trafficlight.getAllProgramLogics("C")
        assert logic.type == 3
        assert [p.state for p in logic.phases] == states
        assert libsumo.simulation.getOption("collision.check-junctions") == "true"
    finally:
        env.close()


# ------------------------------------------------------------------ episodes
def _episodes(name: str, episodes: int, **kwargs: object) -> list[dict]:
    team = TeamPolicy.build(name)
    config = configure_env(EnvConfig.from_kwargs(**kwargs), team)
    return run_episodes(team, episodes, SEEDS, config)


def _mean_speed(records: list[dict]) -> float:
    return sum(r["avg_speed_mps"] for r in records) / len(records)


@pytest.mark.sumo
def test_reference_episodes_are_collision_free_and_the_overpass_is_fastest() -> None:
    records = {name: _episodes(name, 3, density=300) for name in REFERENCE_POLICIES}
    for name, recs in records.items():
        assert sum(r["collisions"] for r in recs) == 0, name
        assert all(2.0 < r["avg_speed_mps"] <= 15.0 for r in recs), (name, recs)
    assert _mean_speed(records["overpass"]) >= _mean_speed(records["sumo"])
    # Seed by seed, too: the same arrivals, and nobody waits for a crossing vehicle.
    for fast, slow in zip(records["overpass"], records["sumo"], strict=True):
        assert fast["avg_speed_mps"] >= slow["avg_speed_mps"] - 0.05


@pytest.mark.sumo
@pytest.mark.parametrize("name", ["signal", "overpass"])
def test_reference_warm_start(name: str) -> None:
    (record,) = _episodes(name, 1, density=300, warmup_steps=300)
    assert record["collisions"] == 0
    assert 2.0 < record["avg_speed_mps"] <= 15.0


@pytest.mark.sumo
def test_the_environment_starts_sumo_with_the_scenarios_junction_checks() -> None:
    env = IntersectionEnv(configure_env(EnvConfig(), policy_class("overpass")))
    try:
        env.reset(seed=SEEDS)
        assert libsumo.simulation.getOption("collision.check-junctions") == "false"
        assert libsumo.trafficlight.getIDList() == ()
    finally:
        env.close()


@pytest.mark.sumo
def test_launcher_applies_the_same_policy_needs() -> None:
    """``cav-launch`` gives the bridge the reference's driver and junction (no process starts)."""
    from stack.launch import parse_args, validate

    args = parse_args(["--policy", "overpass", "--set", "warmup_steps=3"])
    validate(args)
    assert args.overrides == {"warmup_steps": 3, "junction_type": "overpass"}
    assert policy_class(args.policy).cav_driver == "sumo"
    assert args.files.folder == generate(ScenarioConfig(junction_type="overpass")).folder
    args = parse_args(["--policy", "signal", "--set", "junction_type=priority"])
    with pytest.raises(ValueError, match="contradicts policy 'signal'"):
        validate(args)
