"""The paper's ranking across seeds (:mod:`experiments.ranking`): Welch intervals and verdicts
on hand-made method tables."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from experiments.ranking import main, order, rank, welch


def test_welch_against_a_hand_computation() -> None:
    d = welch([1.0, 2.0, 3.0], [0.0, 0.0, 3.0])
    # means 2 and 1; variances of the means 1/3 and 3/3; dof (4/3)^2 / ((1/9 + 1) / 2) = 3.2
    assert d["mean"] == pytest.approx(1.0)
    assert d["ci95"] == pytest.approx(3.182 * math.sqrt(4 / 3))  # t at 3 degrees of freedom
    assert welch([1.0], [0.0, 1.0])["ci95"] is None
    assert welch([1.0, 1.0], [0.0, 0.0]) == {"mean": 1.0, "ci95": 0.0}


def test_the_verdicts() -> None:
    def d(mean: float, half: float) -> dict[str, float | None]:
        return {"mean": mean, "ci95": half}

    assert order(d(1.0, 0.5), d(0.0, 0.2)) == "above"
    assert order(d(1.0, 0.5), d(0.5, 0.2)) == "trade"  # faster, but collides more
    assert order(d(-1.0, 0.5), d(-0.5, 0.2)) == "trade"
    assert order(d(0.3, 0.5), d(0.5, 0.2)) == "not different"
    assert order(d(-1.0, 0.5), d(0.0, 0.2)) == "below"
    assert order(d(0.2, 0.5), d(-1.0, 0.2)) == "not different"
    assert order({"mean": 1.0, "ci95": None}, d(0.0, 0.1)) == "not different"


def _table(speeds: dict[str, list[float]]) -> dict:
    cells = [{"variant": v, "density": 150.0, "checkpoint": "last", "shield": False,
              "runs": [{"seed": s, "avg_speed_mps": x, "collisions": 0.0}
                       for s, x in enumerate(xs)]} for v, xs in speeds.items()]
    return {"cells": cells}


def test_the_ranking_is_reproduced_only_if_both_pairs_are_above(tmp_path: Path) -> None:
    paper = {"qmix": [13.5, 13.4, 13.6], "qmix-original": [11.3, 11.2, 11.4],
             "mappo": [10.5, 10.4, 10.6]}
    (entry,) = rank(_table(paper))
    assert [p["verdict"] for p in entry["pairs"]] == ["above", "above"]
    assert entry["reproduced"] and entry["seeds"]["mappo"] == [0, 1, 2]
    here = {"qmix": [12.5, 12.6, 12.7], "qmix-original": [12.9, 13.0, 13.1],
            "mappo": [13.3, 13.4, 13.5]}
    (entry,) = rank(_table(here))
    assert [p["verdict"] for p in entry["pairs"]] == ["below", "below"]
    assert not entry["reproduced"]
    path = tmp_path / "methods.json"
    path.write_text(json.dumps(_table(here)))
    assert main([str(path)]) == 0
    assert "not reproduced" in (tmp_path / "ranking.md").read_text()
    assert json.loads((tmp_path / "ranking.json").read_text())[0]["reproduced"] is False
    path.write_text(json.dumps({"cells": []}))
    assert main([str(path)]) == 1
