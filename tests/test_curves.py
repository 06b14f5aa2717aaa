"""``cav-report curves``: two runs side by side from real tiny training runs (their curves, their
wall time, their final checkpoints on held-out seeds), and bad input refused by name."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments.methods import main as report_main
from training.train import main as train_main

pytestmark = pytest.mark.sumo

TINY = ["--steps", "480", "--workers", "1", "--eval-every", "4", "--eval-episodes", "1",
        "--confirm-episodes", "2",
        "--set", "episode_steps=40", "--seed", "4"]


def test_two_recipes_side_by_side(tmp_path: Path) -> None:
    small, large = tmp_path / "small", tmp_path / "large"
    assert train_main([*TINY, "--batch-size", "2", "--episodes-per-update", "1",
                       "--out", str(small)]) == 0
    assert train_main([*TINY, "--batch-size", "4", "--episodes-per-update", "2",
                       "--out", str(large)]) == 0
    out = tmp_path / "report"
    assert report_main(["curves", "--run", f"small={small}", "--run", f"large={large}",
                        "--out", str(out), "--episodes", "2"]) == 0
    rows = json.loads((out / "curves.json").read_text())
    assert [r["label"] for r in rows] == ["small", "large"]
    assert [(r["batch_size"], r["episodes_per_update"]) for r in rows] == [(2, 1), (4, 2)]
    assert rows[0]["updates"] > rows[1]["updates"] > 0  # one update per episode against two
    for r in rows:
        assert r["env_steps"] == 480 and r["wall_min"] > 0
        assert r["final_eval_seeds"] == "1000000-1000000"  # the same selection seed for both
        assert [e["seed"] for e in r["held_out_episodes"]] == [2_000_000, 2_000_001]
        assert r["held_out"]["avg_speed_mps"][0] > 0
    table = (out / "curves.md").read_text()
    assert "| small | batch 2, 1 episodes/update |" in table
    assert (out / "curves.png").stat().st_size > 0


def test_bad_runs_and_seeds_are_refused_by_name(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert report_main(["curves", "--run", f"x={tmp_path}", "--out", str(tmp_path / "o")]) == 2
    assert "not a cav-train run folder" in capsys.readouterr().err
    assert report_main(["curves", "--run", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "LABEL=DIR" in capsys.readouterr().err
    assert report_main(["curves", "--run", f"x={tmp_path}", "--out", str(tmp_path / "o"),
                        "--seed", "5"]) == 2
    assert "report" in capsys.readouterr().err
