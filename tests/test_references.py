"""The reference policies beside ``sumo`` (SUMO's drivers at the priority junction): ``signal``
(an actuated traffic light), ``overpass-sumo`` (SUMO's drivers where crossing vehicles do not
interact) and ``overpass``, the limit (the ``accelerate`` rule through that same junction): their
scenarios, what the policies ask of the environment, short real episodes, and the comparison
table's share of the sumo-to-limit gap."""

from __future__ import annotations

import itertools
import json
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import libsumo
import pytest

from cav_core.layout import SLOT_BY_LANE, SLOTS
from cav_nodes.policies import (
    BASELINE_POLICIES,
    LIMIT_POLICY,
    POLICIES,
    REFERENCE_POLICIES,
    SUMO_REFERENCES,
    TeamPolicy,
    policy_class,
)
from sim_bridge.config import (
    JUNCTION_TYPES,
    EnvConfig,
    ScenarioConfig,
    configure_env,
    parse_overrides,
)
from sim_bridge.env import IntersectionEnv
from sim_bridge.scenario import generate, sumo_binary
from tests.ros_helpers import (
    PATIENT,
    fresh_domain_id,
    launch_argv,
    process_group,
    replay_in_process,
    ros_env,
)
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
    assert SUMO_REFERENCES == ("sumo", "signal", "overpass-sumo")
    assert LIMIT_POLICY == "overpass"
    assert REFERENCE_POLICIES == ("sumo", "signal", "overpass-sumo", "overpass")
    for name in ("sumo", "signal", "overpass-sumo", "overpass", "random", "keep", "accelerate",
                 "untrained", "default"):
        assert name in POLICIES
    assert set(REFERENCE_POLICIES) <= set(BASELINE_POLICIES)
    expected = {"sumo": {}, "signal": {"junction_type": "traffic_light"},
                "overpass-sumo": {"junction_type": "overpass"},
                "overpass": {"junction_type": "overpass"}, "random": {}, "keep": {},
                "accelerate": {}, "untrained": {}}
    for name, overrides in expected.items():
        team = TeamPolicy.build(name)
        assert team.name.startswith(name)
        assert team.scenario_overrides == overrides
        # SUMO drives its references; the limit is driven by its policy, like accelerate.
        assert team.cav_driver == ("sumo" if name in SUMO_REFERENCES else "policy")
        assert policy_class(name).scenario_overrides == overrides
        assert policy_class(name).cav_driver == team.cav_driver


def test_a_policy_drives_at_an_overpass_but_never_at_a_signal() -> None:
    """``EnvConfig`` lets a policy drive at every junction type but ``traffic_light`` (a CAV
    under speed mode 0 would run the red light); SUMO may drive at every one."""
    for junction in JUNCTION_TYPES:
        assert EnvConfig.from_kwargs(junction_type=junction, cav_driver="sumo")
        if junction == "traffic_light":
            with pytest.raises(ValueError, match=r"junction_type='traffic_light' is invalid: "
                                                 r"a policy drives the CAVs only at"):
                EnvConfig.from_kwargs(junction_type=junction)
        else:
            config = EnvConfig.from_kwargs(junction_type=junction)
            assert config.cav_driver == "policy" and config.scenario.junction_type == junction
    with pytest.raises(ValueError, match=r"allway_stop, overpass\); 'traffic_light' is a "):
        EnvConfig.from_kwargs(junction_type="traffic_light", cav_driver="policy")


def test_configure_env_applies_the_policy_and_refuses_a_contradiction() -> None:
    base = EnvConfig.from_kwargs(density=300, warmup_steps=5)
    signal = configure_env(base, TeamPolicy.build("signal"))
    assert signal.cav_driver == "sumo" and signal.scenario.junction_type == "traffic_light"
    assert signal.scenario.density_veh_h_lane == 300 and signal.warmup_steps == 5
    overpass = configure_env(base, policy_class("overpass"))
    assert overpass.cav_driver == "policy" and overpass.scenario.junction_type == "overpass"
    assert overpass.warmup_steps == 5
    overpass_sumo = configure_env(base, policy_class("overpass-sumo"))
    assert overpass_sumo.cav_driver == "sumo"
    assert overpass_sumo.scenario.junction_type == "overpass"
    assert overpass_sumo.scenario == overpass.scenario  # one junction, two drivers
    keep = configure_env(EnvConfig(cav_driver="sumo"), TeamPolicy.build("keep"))
    assert keep == EnvConfig()  # the policy's own driver replaces a config's
    # Agreeing settings pass, contradicting ones raise naming the field and the policy.
    requested = parse_overrides(["junction_type=traffic_light"])
    assert configure_env(EnvConfig.from_kwargs(cav_driver="sumo", **requested),
                         policy_class("signal"), requested) == configure_env(
        EnvConfig(), policy_class("signal"))
    # A policy may not drive the CAVs at a signal: SUMO drives that reference.
    with pytest.raises(ValueError, match="only at an unsignalised junction"):
        EnvConfig.from_kwargs(**requested)
    requested = parse_overrides(["junction_type=priority"])  # the default, but set explicitly
    with pytest.raises(ValueError, match=r"junction_type='priority' contradicts policy 'signal'"):
        configure_env(EnvConfig.from_kwargs(**requested), policy_class("signal"), requested)
    with pytest.raises(ValueError, match="junction_type='allway_stop' contradicts"):
        configure_env(EnvConfig.from_kwargs(junction_type="allway_stop"),
                      TeamPolicy.build("overpass"))
    with pytest.raises(ValueError,
                       match="cav_driver='policy' contradicts policy 'overpass-sumo'"):
        configure_env(EnvConfig(), policy_class("overpass-sumo"), {"cav_driver": "policy"})
    with pytest.raises(ValueError, match="cav_driver='sumo' contradicts policy 'overpass'"):
        configure_env(EnvConfig(), policy_class("overpass"), {"cav_driver": "sumo"})
    requested = parse_overrides(["junction_type=overpass"])  # agrees with both overpasses
    for name in ("overpass", "overpass-sumo"):
        assert configure_env(EnvConfig.from_kwargs(**requested), policy_class(name),
                             requested) == configure_env(EnvConfig(), policy_class(name))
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
def test_reference_episodes_are_collision_free_and_the_limit_is_fastest() -> None:
    names = (*REFERENCE_POLICIES, "accelerate")
    records = {name: _episodes(name, 3, density=300) for name in names}
    for name, recs in records.items():
        assert sum(r["collisions"] for r in recs) == 0, name
        assert all(2.0 < r["avg_speed_mps"] <= 15.0 for r in recs), (name, recs)
    # SUMO's drivers at the overpass beat them at the priority junction, seed by seed too: the
    # same arrivals, and nobody waits for a crossing vehicle.
    assert _mean_speed(records["overpass-sumo"]) >= _mean_speed(records["sumo"])
    for fast, slow in zip(records["overpass-sumo"], records["sumo"], strict=True):
        assert fast["avg_speed_mps"] >= slow["avg_speed_mps"] - 0.05
    # The limit: accelerate with no conflicts at all is as fast as every reference.
    for name in names:
        assert _mean_speed(records[LIMIT_POLICY]) >= _mean_speed(records[name]) - 1e-9, name
    # The road side holds nobody at the overpass: the shield intervenes less than at the
    # priority junction, where accelerate is held at the stop lines.
    def interventions(name: str) -> float:
        return sum(r["interventions_per_vehicle"] for r in records[name]) / 3
    assert interventions(LIMIT_POLICY) < interventions("accelerate")


@pytest.mark.sumo
@pytest.mark.parametrize("name", ["signal", "overpass-sumo", "overpass"])
def test_reference_warm_start(name: str) -> None:
    (record,) = _episodes(name, 1, density=300, warmup_steps=300)
    assert record["collisions"] == 0
    assert 2.0 < record["avg_speed_mps"] <= 15.0


@pytest.mark.sumo
@pytest.mark.parametrize(("name", "driver"), [("overpass-sumo", "sumo"), ("overpass", "policy")])
def test_the_environment_starts_sumo_with_the_scenarios_junction_checks(
    name: str, driver: str
) -> None:
    config = configure_env(EnvConfig(), policy_class(name))
    assert config.cav_driver == driver
    env = IntersectionEnv(config)
    try:
        env.reset(seed=SEEDS)
        assert libsumo.simulation.getOption("collision.check-junctions") == "false"
        assert libsumo.trafficlight.getIDList() == ()
    finally:
        env.close()


@pytest.mark.sumo
def test_launcher_applies_the_same_policy_needs(tmp_path: Path) -> None:
    """``cav-launch`` gives the bridge the reference's driver and junction, and the CAV nodes the
    policy (no process starts): the limit runs its CAV nodes, as accelerate does."""
    from stack.launch import build_children, parse_args, validate

    for name, driver in (("overpass", "policy"), ("overpass-sumo", "sumo")):
        args = parse_args(["--policy", name, "--set", "warmup_steps=3"])
        spec = validate(args)
        assert args.overrides == {"warmup_steps": 3, "junction_type": "overpass"}
        assert policy_class(args.policy).cav_driver == driver
        assert args.files.folder == generate(ScenarioConfig(junction_type="overpass")).folder
        children = build_children(args, tmp_path / name, spec, "run-under-test")
        nodes = [c for c in children if c.name.startswith("cav_")]
        assert len(nodes) == 8
        assert all(f"policy:='{name}'" in c.argv for c in nodes)
        (bridge,) = [c for c in children if c.name == "bridge"]
        assert f"cav_driver:='{driver}'" in bridge.argv
        # the followers outwait the bridge's lockstep deadline (1 s by default)
        assert "command_deadline_s:=1.0" in bridge.argv
        assert all("bridge_timeout_s:=6.0" in c.argv for c in nodes)
        assert "config_json:='{\"warmup_steps\": 3, \"junction_type\": \"overpass\"}'" in (
            bridge.argv)
    # a longer deadline: every follower, the recorder too, waits that much longer for the bridge
    args = parse_args(["--policy", "accelerate", "--deadline", "10", "--record",
                       str(tmp_path / "bag")])
    children = build_children(args, tmp_path / "long", validate(args), "run-under-test")
    followers = [c for c in children if c.name != "bridge"]
    assert {c.name for c in followers} == {"recorder", *(f"cav_{k}" for k in range(8))}
    assert all("bridge_timeout_s:=15.0" in c.argv for c in followers)
    args = parse_args(["--policy", "signal", "--set", "junction_type=priority"])
    with pytest.raises(ValueError, match="contradicts policy 'signal'"):
        validate(args)
    args = parse_args(["--policy", "overpass", "--set", "cav_driver=sumo"])
    with pytest.raises(ValueError, match="cav_driver='sumo' contradicts policy 'overpass'"):
        validate(args)


@pytest.mark.ros
@pytest.mark.sumo
def test_cav_launch_drives_the_limit_as_cav_eval_does(tmp_path: Path) -> None:
    """``cav-launch --policy overpass``: the CAV nodes drive accelerate's choices through the
    overpass, step for step what the same policy does in process."""
    out, run_dir, domain = tmp_path / "out.json", tmp_path / "run", fresh_domain_id()
    argv = launch_argv(*PATIENT, "--episodes", "1", "--seed", str(SEEDS), "--density", "300",
                       "--policy", "overpass", "--set", "episode_steps=60", "--json", str(out),
                       "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    report = json.loads(out.read_text())
    assert report["status"] == "complete"
    assert report["config"]["cav_driver"] == "policy"
    assert report["config"]["scenario"]["junction_type"] == "overpass"
    assert all(e["fallback_steps"] == 0 for e in report["episodes"])
    team = TeamPolicy.build("overpass")
    env = IntersectionEnv(configure_env(
        EnvConfig.from_kwargs(density=300, episode_steps=60), team))
    try:
        replay_in_process(report, env, team)
    finally:
        env.close()


# ------------------------------------------------------------------ the comparison table
@pytest.mark.sumo
def test_compare_reports_the_share_of_the_sumo_to_limit_gap(tmp_path: Path, capsys) -> None:
    """``cav-compare``: every row's share of the gap from ``sumo`` to the limit, 0 at ``sumo`` and
    1 at ``overpass``; ``overpass-sumo`` is an ordinary row; a reused ``overpass`` cell measured
    SUMO-driven (before the limit was policy-driven) is run again."""
    from experiments import compare

    assert (compare.FLOOR, compare.CEILING) == ("sumo", "overpass")
    out = tmp_path / "cmp"
    policies = "accelerate,sumo,overpass-sumo,overpass"
    common = ["--densities", "300", "--protocols", "cold", "--episodes", "2", "--seed", "900",
              "--workers", "2", "--set", "episode_steps=60"]
    assert compare.main(["--policies", policies, *common, "--out", str(out)]) == 0
    cells = json.loads((out / "results.json").read_text())["groups"][0]["cells"]
    assert list(cells) == policies.split(",")
    assert cells["overpass"]["config"]["cav_driver"] == "policy"
    assert cells["overpass-sumo"]["config"]["cav_driver"] == "sumo"
    for name in ("overpass", "overpass-sumo"):
        assert cells[name]["config"]["scenario"]["junction_type"] == "overpass"
    speeds = {p: c["mean"]["avg_speed_mps"] for p, c in cells.items()}
    assert cells["sumo"]["gap_share"] == pytest.approx(0.0)
    assert cells["overpass"]["gap_share"] == pytest.approx(1.0)
    for name in ("accelerate", "overpass-sumo"):
        share = (speeds[name] - speeds["sumo"]) / (speeds["overpass"] - speeds["sumo"])
        assert cells[name]["gap_share"] == pytest.approx(share)
    # overpass-sumo is no rule: an ordinary row, paired against the best rule like any other.
    best = max(("accelerate", "sumo"), key=lambda p: speeds[p])
    assert cells[best].get("best_rule") is True
    assert cells["overpass-sumo"]["vs_best_rule"]["rule"] == best
    assert "best_rule" not in cells["overpass-sumo"]
    table = (out / "table.md").read_text()
    header = next(line for line in table.splitlines() if line.startswith("| policy |"))
    assert header.endswith("| share of the sumo-to-limit gap |")
    rows = {line.split(" | ")[0].strip("| "): line for line in table.splitlines()
            if line.startswith("| ") and not line.startswith(("| policy", "| ---"))}
    assert set(rows) == set(policies.split(","))
    assert rows["overpass"].endswith("| 1.00 |") and rows["sumo"].endswith("| 0.00 |")
    assert rows["overpass-sumo"].endswith(f"| {cells['overpass-sumo']['gap_share']:.2f} |")

    # An overpass cell of an older results.json (SUMO-driven) is not taken as the limit.
    stored = json.loads((out / "results.json").read_text())
    stored["groups"][0]["cells"]["overpass"]["config"]["cav_driver"] = "sumo"
    old = tmp_path / "old.json"
    old.write_text(json.dumps(stored))
    capsys.readouterr()
    again = tmp_path / "again"
    assert compare.main(["--policies", "sumo,overpass", *common, "--reuse", str(old),
                         "--out", str(again)]) == 0
    err = capsys.readouterr().err
    assert "reusing sumo 300 cold" in err
    assert "not reusing overpass 300 cold" in err and "cav_driver='sumo'" in err
    reran = json.loads((again / "results.json").read_text())["groups"][0]["cells"]
    assert reran["overpass"]["config"]["cav_driver"] == "policy"
    assert reran["overpass"]["episodes"] == cells["overpass"]["episodes"]
    assert reran["overpass"]["gap_share"] == pytest.approx(1.0)
