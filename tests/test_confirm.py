"""The end-of-run confirmation (:mod:`training.confirm`): a proposed ``best`` other than the last
networks stays only if it dominates them on fresh selection-stream episodes; the decision on
synthetic figures, with the episodes' runner replaced (the real runner is exercised by the
campaign test's tiny runs)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import training.confirm as confirm
from cav_core.seeds import CONFIRM_FIRST, SELECTION, SELECTION_FIRST
from training.run import write_selection
from training.selection import Evaluation

EVAL_SEEDS = tuple(range(SELECTION_FIRST, SELECTION_FIRST + 30))


def _run_folder(tmp_path: Path, count: int, lucky: int | None) -> Path:
    """A run folder with ``count`` evaluations of a flat run (equal figures), evaluation
    ``lucky`` made to dominate on the in-training seeds; each evaluation's checkpoint folder
    holds a file naming it."""
    rng = np.random.default_rng(0)
    collisions, rewards = rng.poisson(1.0, 30).astype(float), 600 + rng.normal(0, 50, 30)
    evaluations = []
    for k in range(count):
        bonus = 60.0 if k == lucky else 0.0
        evaluations.append(Evaluation(k, 40_000 * (k + 1), EVAL_SEEDS, tuple(collisions),
                                      tuple(rewards + bonus)))
    for e in evaluations:
        folder = tmp_path / "checkpoints" / "evals" / f"{e.index:03d}"
        folder.mkdir(parents=True)
        (folder / "which").write_text(str(e.index))
    (tmp_path / "config.json").write_text(json.dumps(
        {"train": {"density": 150.0, "env": {"road_side": "none"}}}))
    write_selection(tmp_path, evaluations, evaluations[-1])
    return tmp_path


class _Runner:
    """Stands in for :func:`training.confirm.greedy_figures`: the given figures per index."""

    def __init__(self, figures: dict[int, tuple[float, float]]) -> None:
        self.figures, self.calls = figures, []

    def __call__(self, folder: Path, density: float, env: dict[str, Any], index: int,
                 first_seed: int, episodes: int) -> Evaluation:
        self.calls.append((folder.name, first_seed, episodes))
        assert density == 150.0 and env == {"road_side": "none"}
        rng = np.random.default_rng(first_seed)
        collisions = rng.poisson(1.0, episodes).astype(float)
        base = 600 + rng.normal(0, 50, episodes)
        extra_collisions, extra_reward = self.figures[index]
        return Evaluation(index, 0, tuple(range(first_seed, first_seed + episodes)),
                          tuple(collisions + extra_collisions), tuple(base + extra_reward))


def _best(run_dir: Path) -> int:
    return int((run_dir / "checkpoints" / "best" / "which").read_text())


def test_the_confirmation_block_is_selection_stream_and_disjoint_from_the_evaluations() -> None:
    assert SELECTION.contains(CONFIRM_FIRST, 10_000)
    assert CONFIRM_FIRST >= SELECTION_FIRST + 10_000  # far beyond any --eval-episodes


@pytest.mark.parametrize(("figures", "kept"), [
    ({3: (0.0, 40.0), 7: (0.0, 0.0)}, 3),   # better on the fresh episodes: kept
    ({3: (0.0, 0.0), 7: (0.0, 0.0)}, 7),    # its lead was luck: the last networks
    ({3: (-0.5, -40.0), 7: (0.0, 0.0)}, 7),  # fewer collisions for less reward: not better
])
def test_a_proposal_stays_only_if_it_dominates_the_last_networks(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        figures: dict[int, tuple[float, float]], kept: int) -> None:
    run_dir = _run_folder(tmp_path, 8, lucky=3)
    runner = _Runner(figures)
    monkeypatch.setattr(confirm, "greedy_figures", runner)
    assert confirm.finish_selection(run_dir, 40) == kept
    assert _best(run_dir) == kept
    assert runner.calls == [("003", CONFIRM_FIRST, 40), ("007", CONFIRM_FIRST, 40)]
    document = json.loads((run_dir / "selection.json").read_text())
    assert document["best_index"] == kept and document["proposed_index"] == 3
    record = document["confirmation"]
    assert record["seeds"] == [CONFIRM_FIRST, CONFIRM_FIRST + 39]
    assert record["proposal_dominates"] is (kept == 3)
    assert record["proposed"]["index"] == 3 and record["last"]["index"] == 7
    # Once confirmed, the same proposal is not run again.
    assert confirm.finish_selection(run_dir, 40) == kept
    assert len(runner.calls) == 2
    # Other episodes: run again.
    confirm.finish_selection(run_dir, 20)
    assert len(runner.calls) == 4


def test_no_confirmation_when_the_proposal_is_the_last_or_none_is_asked(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    runner = _Runner({})
    monkeypatch.setattr(confirm, "greedy_figures", runner)
    flat = _run_folder(tmp_path / "flat", 5, lucky=None)
    assert confirm.finish_selection(flat, 40) == 4
    assert json.loads((flat / "selection.json").read_text())["confirmation"] == {"needed": False}
    unconfirmed = _run_folder(tmp_path / "unconfirmed", 5, lucky=1)
    assert confirm.finish_selection(unconfirmed, 0) == 1
    record = json.loads((unconfirmed / "selection.json").read_text())["confirmation"]
    assert record["episodes"] == 0 and "not confirmed" in record["kept"]
    assert runner.calls == []


def _legacy_folder(tmp_path: Path, best_steps: int = 80_000) -> Path:
    """A run of a version before issue 31: no selection.json, a ``best`` and a ``last``."""
    for name, steps in (("best", best_steps), ("last", 1_500_000)):
        folder = tmp_path / "checkpoints" / name
        folder.mkdir(parents=True)
        (folder / "meta.json").write_text(json.dumps({"steps": steps}))
        (folder / "which").write_text(name)
    (tmp_path / "config.json").write_text(json.dumps(
        {"train": {"density": 150.0, "env": {"road_side": "none"}}}))
    return tmp_path


@pytest.mark.parametrize(("figures", "kept"), [
    ({0: (0.0, 40.0), 1: (0.0, 0.0)}, True),     # the old pick dominates: it stays
    ({0: (0.0, 0.0), 1: (0.0, 0.0)}, False),     # no better: best becomes last
    ({0: (-0.5, -40.0), 1: (0.0, 0.0)}, False),  # fewer collisions for less reward
])
def test_a_run_from_before_the_rule_keeps_its_old_best_only_if_it_dominates(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        figures: dict[int, tuple[float, float]], kept: bool) -> None:
    run_dir = _legacy_folder(tmp_path)
    runner = _Runner(figures)
    monkeypatch.setattr(confirm, "greedy_figures", runner)
    assert confirm.confirm_kept_best(run_dir, 40) is kept
    assert runner.calls == [("best", CONFIRM_FIRST, 40), ("last", CONFIRM_FIRST, 40)]
    checkpoints = run_dir / "checkpoints"
    assert (checkpoints / "best" / "which").read_text() == ("best" if kept else "last")
    assert (checkpoints / confirm.LEGACY_BEST).is_dir() is not kept
    if not kept:  # the old pick is kept aside, not lost
        assert (checkpoints / confirm.LEGACY_BEST / "which").read_text() == "best"
    record = json.loads((run_dir / confirm.LEGACY_RECORD).read_text())
    assert record["old_best_kept"] is kept and record["seeds"] == [CONFIRM_FIRST,
                                                                   CONFIRM_FIRST + 39]
    assert record["old_best"]["steps"] == 80_000 and record["last"]["steps"] == 1_500_000
    # decided once: a second call reads the record, runs nothing and moves nothing
    assert confirm.confirm_kept_best(run_dir, 40) is kept
    assert len(runner.calls) == 2
    assert (checkpoints / "best" / "which").read_text() == ("best" if kept else "last")


def test_the_legacy_confirmation_refuses_runs_it_is_not_for(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(confirm, "greedy_figures", _Runner({}))
    current = _run_folder(tmp_path / "current", 3, lucky=None)
    with pytest.raises(ValueError, match=r"selection\.json"):
        confirm.confirm_kept_best(current, 40)
    broken = _legacy_folder(tmp_path / "broken")
    (broken / "checkpoints" / "last" / "meta.json").unlink()
    with pytest.raises(ValueError, match="checkpoints/last"):
        confirm.confirm_kept_best(broken, 40)
    assert confirm.main([str(broken)]) == 2
    same = _legacy_folder(tmp_path / "same", best_steps=1_500_000)  # best is the last networks
    monkeypatch.setattr(confirm, "greedy_figures", _Runner({0: (0.0, 0.0), 1: (0.0, 0.0)}))
    assert confirm.confirm_kept_best(same, 40) is True


def test_a_run_from_before_the_rule_runs_in_the_scenario_it_recorded(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run_dir = _legacy_folder(tmp_path)
    (run_dir / "config.json").write_text(json.dumps(
        {"train": {"density": 150.0, "env": {"safety_shield": False}}}))
    seen: list[dict[str, Any]] = []

    def runner(folder: Path, density: float, env: dict[str, Any], index: int,
               first_seed: int, episodes: int) -> Evaluation:
        seen.append(env)
        return Evaluation(index, 0, tuple(range(first_seed, first_seed + episodes)),
                          (1.0,) * episodes, (600.0,) * episodes)

    monkeypatch.setattr(confirm, "greedy_figures", runner)
    assert confirm.confirm_kept_best(run_dir, 5) is False  # equal figures: best becomes last
    # the deprecated name read as today's, and the warm-up driver of its time
    assert seen == [{"road_side": "none", "warmup_driver": "sumo"}] * 2
