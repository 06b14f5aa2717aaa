"""``experiments.best_vs_last``: best against last on held-out episodes, and what chose best
(the held-out runner replaced by given per-episode figures)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import experiments.best_vs_last as report
from training.confirm import LEGACY_RECORD


def _records(speed: float, collisions: list[float], reward: float) -> list[dict[str, Any]]:
    return [{"seed": 2_000_000 + k, "avg_speed_mps": speed, "collisions": c,
             "episode_reward": reward + (k % 3)} for k, c in enumerate(collisions)]


def test_best_against_last_and_what_chose_it(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    figures = {"best": _records(11.0, [1.0] * 20, 500.0), "last": _records(12.0, [1.0] * 20,
                                                                           600.0)}
    calls: list[tuple[str, str, Path]] = []

    def fake(run: Path, checkpoint: str, cache: Path, first: int,
             episodes: int) -> list[dict[str, Any]]:
        calls.append((run.name, checkpoint, cache))
        return list(reversed(figures[checkpoint]))  # paired by seed, not by order

    monkeypatch.setattr(report, "held_out", fake)
    run = tmp_path / "results" / "old" / "runs" / "qmix-s0"
    (run / "checkpoints" / "best").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(
        {"train": {"density": 300.0, "env": {"warmup_steps": 300}}}))
    assert report.chosen_by(run).startswith("an earlier rule")
    row = report.compare(run, tmp_path / "eval", 2_000_000, 20)
    assert row["episode_reward"]["mean"] == pytest.approx(-100.0)
    assert row["avg_speed_mps"]["mean"] == pytest.approx(-1.0)
    assert row["best_not_worse"] is False  # less reward, collisions the same
    assert (row["best_speed_mps"], row["last_speed_mps"]) == pytest.approx((11.0, 12.0))
    # a config written before warmup_driver existed is read as that version meant it
    assert row["scenario"] == "300 veh/h/lane, warmup_driver=sumo, warmup_steps=300"
    assert {c[2] for c in calls} == {tmp_path / "eval" / "old"}
    (run / LEGACY_RECORD).write_text(json.dumps({"old_best_kept": False}))
    figures["best"] = figures["last"]
    row = report.compare(run, tmp_path / "eval", 2_000_000, 20)
    assert row["best_not_worse"] is True and row["chosen_by"].endswith("best is last")
    assert "| 12.00 / 12.00 | +0.00 ± 0.00 |" in report.markdown([row], 2_000_000, 20)
    assert "| yes |" in report.markdown([row], 2_000_000, 20)
    (run / "selection.json").write_text("{}")
    assert report.chosen_by(run) == "the rule (selection.json)"
    # bad input: a folder that is not a run
    assert report.main([str(tmp_path / "nothing"), "--out", str(tmp_path / "out")]) == 2
