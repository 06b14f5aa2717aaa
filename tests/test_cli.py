"""Entry points as users and outside checks drive them: cav-eval, cav-bench env, cav-scenario."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from bench.env import run_env_bench
from experiments.evaluate import main as eval_main
from sim_bridge.metrics import METRIC_KEYS
from sim_bridge.scenario import main as scenario_main

pytestmark = pytest.mark.sumo


def test_cav_eval_writes_json_table_plot_and_sumo_outputs(tmp_path, capsys) -> None:
    out = tmp_path / "eval.json"
    png = tmp_path / "eval.png"
    sumo_dir = tmp_path / "sumo"
    code = eval_main(
        ["--policy", "random", "--density", "150", "--episodes", "2", "--seed", "40",
         "--json", str(out), "--plot", str(png), "--sumo-output", str(sumo_dir)]
    )
    assert code == 0
    table = capsys.readouterr().out
    assert "avg speed m/s" in table and "mean" in table
    report = json.loads(out.read_text())
    assert [e["seed"] for e in report["episodes"]] == [40, 41]
    for key in METRIC_KEYS:
        values = [e[key] for e in report["episodes"]]
        assert report["mean"][key] == pytest.approx(np.mean(values))
        assert f"{report['mean'][key]:.2f}" in table
    assert len(report["episodes"][0]["speed_series"]) == 200
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # SUMO's own outputs agree with the episode records.
    for episode in report["episodes"]:
        seed = episode["seed"]
        trips = ET.parse(sumo_dir / f"tripinfo_seed{seed}.xml").getroot()
        assert len(list(trips.iter("tripinfo"))) > 0
        sumo_collisions = list(ET.parse(sumo_dir / f"collisions_seed{seed}.xml").getroot())
        assert len(sumo_collisions) <= episode["collisions"]
        summary = list(ET.parse(sumo_dir / f"summary_seed{seed}.xml").getroot().iter("step"))
        assert float(summary[-1].get("time")) == pytest.approx(20.0, abs=0.11)


@pytest.mark.parametrize(("policy", "driver"), [("overpass", "policy"),
                                               ("overpass-sumo", "sumo")])
def test_cav_eval_runs_the_overpass_references(policy: str, driver: str, tmp_path,
                                               capsys) -> None:
    """``cav-eval --policy overpass``: the limit, accelerate's CAVs driven through the overpass
    junction; ``overpass-sumo``: SUMO's drivers through the same junction."""
    out = tmp_path / f"{policy}.json"
    assert eval_main(["--policy", policy, "--density", "300", "--episodes", "1", "--seed", "40",
                      "--set", "episode_steps=60", "--json", str(out)]) == 0
    assert f"policy={policy} density=300" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["policy"] == policy
    assert report["config"]["cav_driver"] == driver
    assert report["config"]["scenario"]["junction_type"] == "overpass"
    (episode,) = report["episodes"]
    assert episode["collisions"] == 0 and episode["avg_speed_mps"] > 2.0
    # Only a policy-driven run is shielded and has interventions to count.
    assert ("interventions_per_vehicle" in episode) == (driver == "policy")


def test_same_seeds_give_the_same_report(tmp_path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    for path in (a, b):
        args = ["--policy", "keep", "--episodes", "1", "--seed", "9", "--json", str(path)]
        assert eval_main(args) == 0
    assert json.loads(a.read_text())["episodes"] == json.loads(b.read_text())["episodes"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "greedy"], "unknown policy"),
        (["--set", "episode_stepz=10"], "episode_stepz"),
        (["--density", "-5"], "density_veh_h_lane"),
    ],
)
def test_cav_eval_rejects_bad_input(args, message, capsys) -> None:
    assert eval_main([*args, "--episodes", "1"]) == 2
    assert message in capsys.readouterr().err


def test_bench_env_runs_both_sides() -> None:
    result = run_env_bench(episodes=1, seed=0)
    assert result.steps == 200
    assert result.env_steps_per_s > 0 and result.raw_steps_per_s > 0
    assert result.read_only_steps_per_s > 0
    assert result.ratio == pytest.approx(result.env_steps_per_s / result.raw_steps_per_s)
    assert result.ceiling_ratio == pytest.approx(
        result.env_steps_per_s / result.read_only_steps_per_s)


def test_cav_bench_env_measures_every_density_in_one_run(capsys) -> None:
    """The default measures 150 and 300 veh/h/lane; each density's block names its ceiling
    ratio, and the last line stays ``ratio=`` (the first density's)."""
    from bench.cli import main as bench_main

    assert bench_main(["env", "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "density=150 veh/h/lane" in out and "density=300 veh/h/lane" in out
    ceilings = re.findall(r"ceiling_ratio=([0-9.]+) at (\d+)", out)
    assert [d for _, d in ceilings] == ["150", "300"] and all(float(r) > 0 for r, _ in ceilings)
    assert re.fullmatch(r"ratio=[0-9.]+", out.strip().splitlines()[-1])
    with pytest.raises(SystemExit) as refused:
        bench_main(["env", "--density", "150,-3"])
    assert refused.value.code == 2 and "--density '150,-3'" in capsys.readouterr().err


def test_cav_scenario_writes_an_openable_folder(tmp_path, capsys) -> None:
    assert scenario_main(["--out", str(tmp_path / "scen")]) == 0
    assert (tmp_path / "scen" / "intersection.sumocfg").exists()
    assert "sumo-gui" in capsys.readouterr().out
