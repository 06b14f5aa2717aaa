"""``cav-report methods``: a tiny grid trained and evaluated by the one command (its best and
last checkpoints), the table's figures and the paired best-against-last check against the runs'
own evaluation records, and the caches reused on a second run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from experiments.methods import METRICS, PAIRED_KEYS, main, run_name
from sim_bridge.stats import ci95, mean_ci95

pytestmark = pytest.mark.sumo
SETS = ["--set", "episode_steps=40", "--set", "warmup_steps=50"]


def test_the_method_table_of_a_tiny_grid(tmp_path: Path, capsys) -> None:
    runs, out = tmp_path / "runs", tmp_path / "report"
    argv = ["methods", "--runs", str(runs), "--out", str(out), "--episodes", "2",
            "--seed", "2000000", "--train", "--variants", "qmix,mappo", "--densities", "150",
            "--obs", "paper", "--seeds", "0,1", "--steps", "400", *SETS]
    assert main(argv) == 0
    names = sorted(p.name for p in runs.iterdir() if p.is_dir())
    assert names == sorted(run_name(v, "paper", 150.0, s) for v in ("qmix", "mappo")
                           for s in (0, 1))
    config = json.loads((runs / run_name("mappo", "paper", 150.0, 1) / "config.json").read_text())
    assert config["env"]["episode_steps"] == 40 and config["env"]["warmup_steps"] == 50

    document = json.loads((out / "methods.json").read_text())
    assert document["checkpoints"] == ["best", "last"]
    cells = {(c["variant"], c["checkpoint"], c["shield"]): c for c in document["cells"]}
    assert set(cells) == {(v, ck, s) for v in ("qmix", "mappo") for ck in ("best", "last")
                          for s in (True, False)}

    def records_of(variant: str, seed: int, checkpoint: str, shield: bool) -> list[dict]:
        folder = runs / run_name(variant, "paper", 150.0, seed) / "eval"
        prefix = "" if checkpoint == "best" else f"{checkpoint}-"
        [cache] = folder.glob(f"{prefix}warm-s2000000x2-set*-{'shield' if shield else 'noshield'}"
                              ".json")
        records = json.loads(cache.read_text())["episodes"]
        assert [r["seed"] for r in records] == [2000000, 2000001]
        return records

    for (variant, checkpoint, shield), cell in cells.items():
        assert cell["seeds"] == [0, 1] and cell["budget_steps"] == [400, 400]
        for key, _ in METRICS:
            per_run = [np.mean([r[key] for r in records_of(variant, seed, checkpoint, shield)])
                       for seed in (0, 1)]
            assert cell["figures"][key]["mean"] == pytest.approx(np.mean(per_run))
            assert cell["figures"][key]["ci95"] == pytest.approx(ci95(per_run))
    # the paired check of every run and shield setting: best - last episode by episode
    checks = {(c["variant"], c["seed"], c["shield"]): c for c in document["best_vs_last"]}
    assert set(checks) == {(v, seed, s) for v in ("qmix", "mappo") for seed in (0, 1)
                           for s in (True, False)}
    for (variant, seed, shield), check in checks.items():
        best = records_of(variant, seed, "best", shield)
        last = records_of(variant, seed, "last", shield)
        for key, _ in PAIRED_KEYS:
            mean, half = mean_ci95([b[key] - a[key] for b, a in zip(best, last, strict=True)])
            assert check[key] == {"mean": pytest.approx(mean), "ci95": pytest.approx(half)}
        worse = (check["collisions"]["mean"] > check["collisions"]["ci95"]
                 or (abs(check["collisions"]["mean"]) <= check["collisions"]["ci95"]
                     and check["episode_reward"]["mean"] < -check["episode_reward"]["ci95"]))
        assert check["best_not_worse"] is (not worse)
        [entry] = [r for r in cells[(variant, "best", shield)]["runs"] if r["seed"] == seed]
        assert entry["path"] == check["path"]
        assert entry["best_minus_last"] == {k: v for k, v in check.items() if k in
                                            entry["best_minus_last"]}
        assert all("best_minus_last" not in r for r in cells[(variant, "last", shield)]["runs"])
    references = {(r["policy"], r["shield"]) for r in document["references"]}
    assert references == {(p, s) for p in ("overpass", "overpass-sumo", "sumo", "signal",
                                           "accelerate")
                          for s in (True, False)}
    # The policy-driven references (the limit, accelerate) ran with and without the shield,
    # the SUMO-driven ones once; the limit is accelerate at the overpass, SUMO drives the other.
    cached = sorted(p.name for p in (out / "refs").iterdir())
    for policy in ("overpass", "accelerate"):
        assert sum(n.startswith(f"{policy}-d150-") for n in cached) == 2, cached
    for policy in ("overpass-sumo", "sumo", "signal"):
        assert sum(n.startswith(f"{policy}-d150-") for n in cached) == 1, cached
    [limit] = (out / "refs").glob("overpass-d150-*-shield.json")
    limit_config = json.loads(limit.read_text())["config"]
    assert limit_config["cav_driver"] == "policy"
    assert limit_config["scenario"]["junction_type"] == "overpass"
    # Every row's share of the sumo-to-limit gap: 0 at sumo, 1 at the limit run the same way.
    refs = {(r["policy"], r["shield"]): r for r in document["references"]}
    for shield in (True, False):
        floor = refs[("sumo", shield)]["figures"]["avg_speed_mps"]["mean"]
        ceiling = refs[("overpass", shield)]["figures"]["avg_speed_mps"]["mean"]
        assert refs[("sumo", shield)]["gap_share"] == pytest.approx(0.0)
        assert refs[("overpass", shield)]["gap_share"] == pytest.approx(1.0)
        for row in [r for (_, s), r in refs.items() if s == shield] + [
                c for c in document["cells"] if c["shield"] == shield]:
            share = (row["figures"]["avg_speed_mps"]["mean"] - floor) / (ceiling - floor)
            assert row["gap_share"] == pytest.approx(share)
    table = (out / "methods.md").read_text()
    assert table.count("| share of the sumo-to-limit gap |") == 2  # with and without the shield
    assert "150: share of the sumo-to-limit gap" in table.split("## Summary")[1]
    limit_rows = [line for line in table.splitlines()
                  if line.startswith("| `overpass` (reference) | - | - | - |")]
    assert len(limit_rows) == 2 and all(line.endswith("| 1.00 |") for line in limit_rows)
    assert "| `mappo` (best) | paper | 2 | 0.4k (paper 1.5M) |" in table
    assert "| `mappo` (last) | paper | 2 | 0.4k (paper 1.5M) |" in table
    assert "| moving speed m/s |" in table
    paired = table.split("## Best against last checkpoint")[1]
    for variant in ("qmix", "mappo"):
        for seed in (0, 1):
            assert paired.count(f"| {run_name(variant, 'paper', 150.0, seed)} | with") == 2
    assert "paper: PPO (quoted)" in table and "without the safety shield" in table
    summary_rows = table.split("## Summary")[1].split("\n## ")[0]
    assert "| `mappo` (paper, best) | 2 |" in summary_rows
    assert "| `mappo` (paper, last) | 2 |" in summary_rows
    assert "| paper: PPO (quoted) | 3 |" in summary_rows
    assert sorted(p.stem for p in (out / "configs").iterdir()) == names
    for png in ("episode_150.png", "learning_150.png", "snapshot.png"):
        assert (out / png).stat().st_size > 10_000

    # again: every evaluation comes from its cache, and the table is the same
    capsys.readouterr()
    again = [a for a in argv if a != "--train"]
    assert main(again) == 0
    assert "evaluations of" not in capsys.readouterr().err
    assert (out / "methods.md").read_text() == table

    # a run still training (fewer steps than its budget) is left out; a checkpoint rewritten
    # since its evaluation is evaluated again (with and without the shield)
    unfinished = runs / "qmix-paper-d150-s9"
    shutil.copytree(runs / run_name("qmix", "paper", 150.0, 0), unfinished)
    config = json.loads((unfinished / "config.json").read_text())
    config["train"]["steps"] = 800
    (unfinished / "config.json").write_text(json.dumps(config))
    rewritten = runs / run_name("mappo", "paper", 150.0, 0) / "checkpoints" / "best"
    shutil.copyfile(runs / run_name("qmix", "paper", 150.0, 1) / "checkpoints" / "best" /
                    "model.safetensors", rewritten / "model.safetensors")
    assert main(again) == 0
    err = capsys.readouterr().err
    assert "2 evaluations of 2 episodes to run" in err
    assert "left out qmix-paper-d150-s9: trained 400 of its 800 steps" in err
    table = (out / "methods.md").read_text()
    assert "| `qmix` (best) | paper | 2 |" in table  # the cell holds the two finished seeds only
    assert "Left out, not trained to their budget: qmix-paper-d150-s9 (400 of 800 steps)" in table


def test_the_report_refuses_bad_input(tmp_path: Path, capsys) -> None:
    assert main(["methods", "--runs", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "--runs" in capsys.readouterr().err
    assert main(["methods", "--runs", str(tmp_path), "--out", str(tmp_path),
                 "--variants", "qmix,dqn"]) == 2
    assert "dqn" in capsys.readouterr().err
    assert main(["methods", "--runs", str(tmp_path), "--out", str(tmp_path),
                 "--set", "safety_shield=false"]) == 2
    assert "axes" in capsys.readouterr().err
    assert main(["methods", "--runs", str(tmp_path), "--out", str(tmp_path)]) == 1
    assert "no finished training run" in capsys.readouterr().err
    # a reported figure needs held-out seeds; a bad density list names its flag
    assert main(["methods", "--runs", str(tmp_path), "--out", str(tmp_path),
                 "--seed", "5000"]) == 2
    assert "held-out" in capsys.readouterr().err
    assert main(["methods", "--runs", str(tmp_path), "--out", str(tmp_path),
                 "--densities", "abc"]) == 2
    assert "--densities 'abc'" in capsys.readouterr().err
