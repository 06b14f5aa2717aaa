"""The road side as one setting: ``road_side=zones|box|conservative|none|free``, the deprecated
``safety_shield`` / ``conflict_model`` mapped onto it, the spec and recorded configurations that
predate it, ``--set`` values checked by type, and the warm-up the policy drives."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import sim_bridge.config as config_module
from cav_core.spec import CavSpec
from cav_nodes.policies import TeamPolicy
from sim_bridge.config import ROAD_SIDES, EnvConfig, map_deprecated
from sim_bridge.road_side import ROAD_SIDE_CLASSES, NoRoadSide, ZoneRoadSide

# ---------------------------------------------------------------------- settings


@pytest.fixture(autouse=True)
def fresh_notices(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test sees the deprecation notices anew (they print once per process)."""
    monkeypatch.setattr(config_module, "_noticed", set())


def test_every_road_side_has_one_class_and_zones_is_the_default() -> None:
    assert tuple(ROAD_SIDE_CLASSES) == ROAD_SIDES
    assert all(cls.name == name for name, cls in ROAD_SIDE_CLASSES.items())
    assert EnvConfig().road_side == "zones" and EnvConfig().warmup_driver == "policy"
    assert [EnvConfig(road_side=r).shielded for r in ROAD_SIDES] == [
        r != "none" for r in ROAD_SIDES]


@pytest.mark.parametrize(("old", "new"), [
    ({"safety_shield": False}, "none"),
    ({"safety_shield": True}, "zones"),
    ({"conflict_model": "box"}, "box"),
    ({"safety_shield": True, "conflict_model": "conservative"}, "conservative"),
    ({"safety_shield": False, "conflict_model": "box"}, "none"),
])
def test_the_old_names_map_to_the_road_side_with_a_one_line_notice(
    old: dict, new: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert EnvConfig.from_kwargs(**old).road_side == new
    notices = capsys.readouterr().err.strip().splitlines()
    assert len(notices) == len(old)
    assert all("deprecated" in line and f"road_side={new}" in line for line in notices)
    EnvConfig.from_kwargs(**old)
    assert capsys.readouterr().err == ""  # once per process


def test_old_and_new_names_together_or_bad_old_values_are_refused() -> None:
    with pytest.raises(ValueError, match="road_side alone"):
        EnvConfig.from_kwargs(safety_shield=False, road_side="none")
    with pytest.raises(ValueError, match="safety_shield"):
        map_deprecated({"safety_shield": "no"})
    with pytest.raises(ValueError, match="conflict_model"):
        map_deprecated({"conflict_model": "free"})
    with pytest.raises(ValueError, match="road_side"):
        EnvConfig.from_kwargs(road_side="zone")
    with pytest.raises(ValueError, match="warmup_driver"):
        EnvConfig.from_kwargs(warmup_driver="human")


@pytest.mark.parametrize(("name", "value"), [
    ("episode_steps", True), ("episode_steps", 2.5), ("episode_steps", "200"),
    ("warmup_steps", "abc"), ("density", "abc"), ("density", True), ("step_length_s", None),
    ("terminate_on_collision", 1), ("terminate_on_collision", "yes"), ("obs", 3),
    ("road_side", False), ("initial_vehicles_per_lane", 1.0), ("idm_delta", [4]),
])
def test_every_set_value_is_checked_by_type_naming_the_field(name: str, value: object) -> None:
    field = "density_veh_h_lane" if name == "density" else name
    with pytest.raises(ValueError, match=f"config value {field}="):
        EnvConfig.from_kwargs(**{name: value})


def test_a_spec_written_before_the_road_side_reads_it_from_the_stopping_margin() -> None:
    spec = CavSpec(junction_entry_m=10.4)
    assert spec.road_side == "zones"
    assert CavSpec(junction_entry_m=10.4, stop_margin_m=None).road_side == "none"
    old = spec.as_dict()
    del old["road_side"]
    assert CavSpec.from_dict(old).road_side == "zones"
    assert CavSpec.from_dict({**old, "stop_margin_m": None}).road_side == "none"
    box = dataclasses.replace(spec, road_side="box")
    assert CavSpec.from_json(box.to_json()) == box
    assert box.differences(spec) == ["road_side: 'box' != 'zones'"]
    assert box.differences(spec, ignore=("road_side",)) == []


def test_a_recorded_config_from_before_the_road_side_had_sumo_drive_its_warm_up(
    capsys: pytest.CaptureFixture[str]
) -> None:
    old = {k: v for k, v in EnvConfig().as_dict().items() if k != "scenario"}
    old.update(EnvConfig().as_dict()["scenario"])
    del old["road_side"], old["warmup_driver"]
    old.update(safety_shield=False, conflict_model="zones")
    config = EnvConfig.from_recorded(old)
    assert (config.road_side, config.warmup_driver) == ("none", "sumo")
    assert capsys.readouterr().err == ""  # data is mapped silently
    new = {**old, "road_side": "box", "warmup_driver": "policy"}
    del new["safety_shield"], new["conflict_model"]
    assert EnvConfig.from_recorded(new).road_side == "box"
    assert EnvConfig.from_recorded(new).warmup_driver == "policy"


def test_the_shipped_checkpoints_written_before_the_road_side_still_load() -> None:
    from cav_nodes.checkpoint import read_checkpoint_spec
    from stack.run_setup import shield_load_spec

    folder = Path(__file__).resolve().parents[1] / "policies" / "coordination-150"
    meta = json.loads((folder / "meta.json").read_text())
    assert "road_side" not in meta["spec"]  # written by the earlier version
    trained = read_checkpoint_spec(folder)
    assert trained is not None and trained.road_side == "zones"
    for road_side in ("box", "conservative", "none"):
        spec = dataclasses.replace(
            trained, road_side=road_side, stop_margin_m=None if road_side == "none" else 1.0)
        load = shield_load_spec(str(folder), spec)
        TeamPolicy.build(str(folder), spec=load)  # loads: the road side is provenance


# ---------------------------------------------------------------------- on libsumo


def _speeds(values: dict, steps: int) -> tuple[list[float], list[bool], dict]:
    from sim_bridge.env import IntersectionEnv

    env = IntersectionEnv(EnvConfig.from_kwargs(**values))
    team = TeamPolicy.build("accelerate", spec=env.spec)
    warm = []
    try:
        env.reset(seed=4_100_000)
        team.reset(4_100_000)
        for _ in range(steps):
            warm.append(env.warming_up)
            _, _, info = env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
            assert info["warmup"] == warm[-1]
        return list(env.metrics.speed_series), warm, info
    finally:
        env.close()


@pytest.mark.sumo
@pytest.mark.parametrize("road_side", ["zones", "none"])
def test_a_policy_driven_warm_up_is_the_head_of_one_longer_run(road_side: str) -> None:
    """With ``warmup_driver=policy`` the warm-up is the same simulation as a run from time 0:
    the scored episode is exactly that run's last ``episode_steps`` steps, under the road side
    being measured."""
    warmup, steps = 40, 30
    base = {"road_side": road_side, "density": 300.0}
    scored, warm, info = _speeds({**base, "warmup_steps": warmup, "episode_steps": steps},
                                 warmup + steps)
    whole, _, _ = _speeds({**base, "episode_steps": warmup + steps}, warmup + steps)
    assert warm == [True] * warmup + [False] * steps
    assert "episode" in info and info["episode"]["avg_speed_mps"] == pytest.approx(
        float(np.nanmean(whole[warmup:])))
    assert scored == whole[warmup:]


@pytest.mark.sumo
def test_the_two_warm_up_drivers_start_the_episode_from_different_traffic() -> None:
    from sim_bridge.env import IntersectionEnv

    starts = {}
    for driver in ("policy", "sumo"):
        env = IntersectionEnv(EnvConfig.from_kwargs(density=300.0, warmup_steps=100,
                                                    warmup_driver=driver, episode_steps=5))
        team = TeamPolicy.build("accelerate", spec=env.spec)
        try:
            env.reset(seed=4_100_001)
            team.reset(4_100_001)
            assert env.step_index == (-100 if driver == "policy" else 0)
            while env.warming_up:
                env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
            assert env.step_index == 0 and env.steps == 0
            starts[driver] = np.stack(env.get_obs())
        finally:
            env.close()
    assert not np.array_equal(starts["policy"], starts["sumo"])


@pytest.mark.sumo
def test_every_road_side_builds_its_class() -> None:
    from sim_bridge.env import IntersectionEnv

    for road_side in ROAD_SIDES:
        env = IntersectionEnv(EnvConfig.from_kwargs(road_side=road_side))
        try:
            assert type(env.road_side) is ROAD_SIDE_CLASSES[road_side]
            assert env.spec.road_side == road_side
        finally:
            env.close()
    sumo_driven = IntersectionEnv(EnvConfig.from_kwargs(road_side="box", cav_driver="sumo"))
    try:
        assert type(sumo_driven.road_side) is NoRoadSide  # SUMO's junction decides
    finally:
        sumo_driven.close()
    free = IntersectionEnv(EnvConfig.from_kwargs(road_side="free"))
    try:
        assert isinstance(free.road_side, ZoneRoadSide)
        assert all(z is None for row in free.road_side.table.zones for z in row)
    finally:
        free.close()


@pytest.mark.sumo
@pytest.mark.parametrize("road_side", ["none", "zones", "box", "conservative"])
def test_cav_eval_and_cav_compare_run_under_every_road_side(
    tmp_path: Path, road_side: str
) -> None:
    """The same two short episodes through ``cav-eval`` and ``cav-compare``: the road side is
    the one asked for, and both tools give the same records."""
    from experiments.compare import main as compare_main
    from experiments.evaluate import main as eval_main

    sets = ["--set", f"road_side={road_side}", "--set", "episode_steps=30"]
    out = tmp_path / "eval.json"
    assert eval_main(["--policy", "accelerate", "--density", "300", "--episodes", "2",
                      *sets, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["config"]["road_side"] == road_side
    assert compare_main(["--policies", "accelerate", "--densities", "300", "--protocols",
                         "cold", "--episodes", "2", "--workers", "1", *sets,
                         "--out", str(tmp_path / "compare")]) == 0
    results = json.loads((tmp_path / "compare" / "results.json").read_text())
    (cell,) = results["groups"][0]["cells"].values()
    assert cell["config"]["road_side"] == road_side
    assert [e["avg_speed_mps"] for e in cell["episodes"]] == [
        e["avg_speed_mps"] for e in report["episodes"]]
