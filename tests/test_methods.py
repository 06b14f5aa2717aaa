"""``cav-report methods``: a tiny grid trained and evaluated by the one command, the table's
figures against the runs' own evaluation records, and the caches reused on a second run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from experiments.methods import METRICS, main, run_name
from sim_bridge.stats import ci95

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
    cells = {(c["variant"], c["shield"]): c for c in document["cells"]}
    assert set(cells) == {(v, s) for v in ("qmix", "mappo") for s in (True, False)}
    for (variant, shield), cell in cells.items():
        assert cell["seeds"] == [0, 1] and cell["budget_steps"] == [400, 400]
        tag = "shield" if shield else "noshield"
        for key, _ in METRICS:
            per_run = []
            for seed in (0, 1):
                folder = runs / run_name(variant, "paper", 150.0, seed) / "eval"
                [cache] = folder.glob(f"warm-s2000000x2-set*-{tag}.json")
                records = json.loads(cache.read_text())["episodes"]
                assert [r["seed"] for r in records] == [2000000, 2000001]
                per_run.append(np.mean([r[key] for r in records]))
            assert cell["figures"][key]["mean"] == pytest.approx(np.mean(per_run))
            assert cell["figures"][key]["ci95"] == pytest.approx(ci95(per_run))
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
    assert "| `mappo` | paper | 2 | 0.4k (paper 1.5M) |" in table
    assert "paper: PPO (quoted)" in table and "without the safety shield" in table
    summary_rows = table.split("## Summary")[1].split("\n## ")[0]
    assert "| `mappo` (paper) | 2 |" in summary_rows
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
    assert "| `qmix` | paper | 2 |" in table  # the cell holds the two finished seeds only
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
