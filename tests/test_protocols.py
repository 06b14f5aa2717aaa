"""Evaluation protocols, confidence intervals, the shield's intervention count and the comparison
command (real libsumo, short episodes)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from cav_nodes.policies import TeamPolicy
from experiments import compare
from experiments.evaluate import main as eval_main
from experiments.evaluate import protocol_overrides
from sim_bridge.config import EnvConfig
from sim_bridge.stats import ci95, gap_share, paired_difference, t_quantile_975
from training.rollout import run_episodes


def test_t_quantiles_and_intervals() -> None:
    assert t_quantile_975(1) == 12.706 and t_quantile_975(29) == 2.045
    assert 2.021 > t_quantile_975(45) > 2.009  # interpolated between 40 and 50
    assert 1.962 < t_quantile_975(1000) < 1.963  # table: 1.9623
    # Four values 1, 2, 3, 4: s = 1.291, half-width 3.182 * 1.291 / 2.
    assert ci95([1.0, 2.0, 3.0, 4.0]) == pytest.approx(3.182 * 1.2909944 / 2)
    assert ci95([5.0]) == 0.0
    diff, half = paired_difference([2.0, 3.0, 4.0], [1.0, 2.0, 3.5])
    assert diff == pytest.approx(2.5 / 3) and half > 0
    assert gap_share(9.0, 7.0, 11.0) == 0.5 and math.isnan(gap_share(1.0, 2.0, 2.0))


def test_continuous_protocol_overrides() -> None:
    assert protocol_overrides({"x": 1}, None) == {"x": 1}
    hour = protocol_overrides({}, 3600.0)
    assert hour == {"episode_steps": 36000, "warmup_steps": 600,
                    "demand_duration_s": pytest.approx(3660.1)}
    assert protocol_overrides({"warmup_steps": 0}, 30.0)["warmup_steps"] == 0
    with pytest.raises(ValueError, match="episode_steps"):
        protocol_overrides({"episode_steps": 5}, 30.0)
    with pytest.raises(ValueError, match="duration"):
        protocol_overrides({}, -1.0)


@pytest.mark.sumo
def test_continuous_run_reports_demand_served_and_queue(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    assert eval_main(["--policy", "accelerate", "--duration", "60", "--density", "300",
                      "--episodes", "2", "--seed", "900", "--set", "warmup_steps=100",
                      "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["config"]["episode_steps"] == 600 and report["config"]["warmup_steps"] == 100
    for record in report["episodes"]:
        assert record["steps"] == 600 and record["demand_veh_h"] == 2400.0
        assert record["served_share"] == pytest.approx(record["throughput_veh_h"] / 2400.0)
        assert record["queue_end_veh"] > 0 and record["collisions"] == 0
    values = [r["avg_speed_mps"] for r in report["episodes"]]
    assert report["ci95"]["avg_speed_mps"] == pytest.approx(ci95(values))
    assert set(report["ci95"]) == set(report["mean"])


@pytest.mark.sumo
def test_interventions_are_counted_where_the_shield_changes_the_choice() -> None:
    config = EnvConfig.from_kwargs(density=300, episode_steps=150)
    accelerate = run_episodes(TeamPolicy.build("accelerate"), 1, 900, config)[0]
    # "As fast as the mask allows" is held back at the stop lines: the shield intervenes.
    assert accelerate["interventions_per_vehicle"] > 0
    assert 0 < accelerate["intervention_share"] < 1
    # A uniform draw has no preference; SUMO-driven references have no shield.
    assert "interventions_per_vehicle" not in run_episodes(
        TeamPolicy.build("random"), 1, 900, config)[0]
    sumo_config = EnvConfig.from_kwargs(density=300, episode_steps=150, cav_driver="sumo")
    assert "interventions_per_vehicle" not in run_episodes(
        TeamPolicy.build("sumo"), 1, 900, sumo_config)[0]


@pytest.mark.sumo
def test_compare_command_table(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    stored = tmp_path / "keep.json"  # a run made elsewhere, put beside the cells
    assert eval_main(["--policy", "keep", "--episodes", "2", "--seed", "900", "--set",
                      "warmup_steps=300", "--json", str(stored)]) == 0
    assert compare.main(["--policies", "accelerate,sumo,overpass", "--densities", "150",
                         "--protocols", "warm", "--episodes", "2", "--seed", "900",
                         "--workers", "1", "--add", f"stored-keep={stored}",
                         "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    cells = results["groups"][0]["cells"]
    assert cells["overpass"]["config"]["scenario"]["junction_type"] == "overpass"
    assert cells["accelerate"]["config"]["warmup_steps"] == 300
    keep = json.loads(stored.read_text())
    assert cells["stored-keep"]["mean"]["avg_speed_mps"] == pytest.approx(
        keep["mean"]["avg_speed_mps"])
    speeds = {p: c["mean"]["avg_speed_mps"] for p, c in cells.items()}
    assert cells["overpass"]["gap_share"] == pytest.approx(1.0)
    assert cells["sumo"]["gap_share"] == pytest.approx(0.0)
    share = (speeds["accelerate"] - speeds["sumo"]) / (speeds["overpass"] - speeds["sumo"])
    assert cells["accelerate"]["gap_share"] == pytest.approx(share)
    best = max(("accelerate", "sumo"), key=lambda p: speeds[p])
    other = cells["overpass"]["vs_best_rule"]
    assert other["rule"] == best
    assert other["speed_diff_mps"] == pytest.approx(speeds["overpass"] - speeds[best])
    table = (out / "table.md").read_text()
    assert "| overpass |" in table and "±" in table
    assert (out / "speed.png").stat().st_size > 1000
    # An earlier run's cells are reused: only the new policy runs, the table is the same.
    again = tmp_path / "again"
    assert compare.main(["--policies", "accelerate,sumo,overpass,keep", "--densities", "150",
                         "--protocols", "warm", "--episodes", "2", "--seed", "900",
                         "--workers", "1", "--reuse", str(out / "results.json"),
                         "--out", str(again)]) == 0
    reran = json.loads((again / "results.json").read_text())["groups"][0]["cells"]
    assert reran["sumo"]["episodes"] == cells["sumo"]["episodes"]
    assert reran["keep"]["mean"]["avg_speed_mps"] == pytest.approx(
        keep["mean"]["avg_speed_mps"])
    assert compare.main(["--policies", "sumo", "--episodes", "3", "--seed", "900",
                         "--reuse", str(out / "results.json"), "--out", str(again)]) == 2
    assert compare.main(["--protocols", "lukewarm", "--out", str(out)]) == 2
    assert compare.main(["--add", "nothing", "--out", str(out)]) == 2
    # A stored run of other seeds cannot be paired with the cell's.
    assert compare.main(["--policies", "sumo", "--densities", "150", "--episodes", "2",
                         "--seed", "950", "--workers", "1", "--add", f"k={stored}",
                         "--out", str(out)]) == 2


@pytest.mark.sumo
def test_a_shielded_network_runs_without_the_shield_on_request(tmp_path: Path) -> None:
    """``--set road_side=none`` shows what the network alone has learnt: a paper-observation
    checkpoint trained under the road side (``policies/qmix-150``) loads (its only difference is
    the mask's margin) and drives. The shipped default observes the road side (``obs=v2x``) and
    is refused without one."""
    out = tmp_path / "unshielded.json"
    assert eval_main(["--policy", "default", "--episodes", "1", "--seed", "900", "--set",
                      "road_side=none", "--set", "episode_steps=60",
                      "--json", str(out)]) == 2
    shielded = str(Path(__file__).resolve().parents[1] / "policies" / "qmix-150")
    assert eval_main(["--policy", shielded, "--episodes", "1", "--seed", "900", "--set",
                      "road_side=none", "--set", "episode_steps=60",
                      "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["config"]["road_side"] == "none"
    assert "interventions_per_vehicle" not in report["episodes"][0]


@pytest.mark.sumo
def test_a_network_trained_without_the_shield_runs_under_it(tmp_path: Path) -> None:
    """The paper's setting the other way round: a checkpoint trained with
    ``road_side=none`` loads under the road side (again only the mask's margin differs) and
    the shield keeps it collision-free; any other difference is still refused."""
    from training.train import main as train_main

    run = tmp_path / "run"
    assert train_main(["--steps", "160", "--workers", "1", "--batch-size", "2",
                       "--eval-every", "0", "--eval-episodes", "1", "--set",
                       "road_side=none", "--set", "episode_steps=40",
                       "--out", str(run)]) == 0
    checkpoint = str(run / "checkpoints" / "last")
    out = tmp_path / "shielded.json"
    assert eval_main(["--policy", checkpoint, "--episodes", "2", "--seed", "900", "--set",
                      "episode_steps=60", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["config"]["road_side"] == "zones"
    assert sum(e["collisions"] for e in report["episodes"]) == 0
    assert eval_main(["--policy", checkpoint, "--episodes", "1", "--seed", "900", "--set",
                      "obs=v2x"]) == 2  # another observation is another network
