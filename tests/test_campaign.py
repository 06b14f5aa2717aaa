"""Campaigns (:mod:`experiments.campaign`): a run is trained, kept small, never trained twice;
the report (:mod:`experiments.campaign_report`) evaluates best and last on held-out episodes."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import pytest

from cav_core.seeds import CONFIRM_FIRST
from experiments.campaign import (
    CAMPAIGNS,
    TRICKS,
    Campaign,
    CampaignRun,
    finished,
    run_campaign,
)
from experiments.campaign_report import (
    add_seed_intervals,
    build,
    markdown,
    plot_curves,
    setting_curves,
    setting_of,
    verdict,
)
from experiments.curves import curve, read_metrics
from training.config import TrainConfig, given_fields
from training.confirm import finish_selection
from training.selection import best_not_worse

TINY = ("--eval-every", "4", "--eval-episodes", "2", "--confirm-episodes", "3",
        "--workers", "1")


def test_names_and_the_verdict() -> None:
    assert setting_of("qmix-lr-none-s1") == ("qmix-lr-none", 1)
    with pytest.raises(ValueError, match="setting"):
        setting_of("qmix")
    # more collisions beyond the interval: worse; less reward beyond it: worse
    assert not best_not_worse([1.0] * 10, [0.0] * 10)
    assert not best_not_worse([0.0] * 10, [-5.0, -6.0] * 5)
    assert best_not_worse([0.0] * 10, [-5.0, 6.0] * 5)  # reward within the noise
    assert not best_not_worse([-1.0] * 10, [-50.0] * 10)  # fewer collisions, less reward
    assert best_not_worse([-1.0] * 10, [0.0] * 10)


def test_the_verdict_against_a_baseline_and_the_ablations_baselines() -> None:
    def d(mean: float, half: float) -> dict[str, float]:
        return {"mean": mean, "ci95": half}

    assert verdict(d(0.0, 0.1), d(5.0, 1.0)) == "better"  # more reward, collisions the same
    assert verdict(d(-0.5, 0.1), d(0.0, 1.0)) == "better"
    assert verdict(d(0.5, 0.1), d(0.0, 1.0)) == "worse"
    assert verdict(d(-0.5, 0.1), d(-5.0, 1.0)) == "trade"
    assert verdict(d(0.05, 0.1), d(0.5, 1.0)) == "no difference"
    ablation = CAMPAIGNS["ablation"]
    settings = {setting_of(r.name)[0] for r in ablation.runs}
    assert len(ablation.runs) == 30 and len(settings) == 16
    assert set(ablation.baselines) == settings - {"original", "modified", "original-b64"}
    assert ablation.baselines["modified-b64"] == "original-b64"  # the ranking at batch 64
    for name in ("original-b64-s0", "modified-b64-s0"):
        run = next(r for r in ablation.runs if r.name == name)
        twin = next(r for r in ablation.runs if r.name == name.replace("-b64", ""))
        a = TrainConfig(**given_fields(run.command(Path("x"))))
        b = TrainConfig(**given_fields(twin.command(Path("x"))))
        assert (a.batch_size, b.batch_size) == (64, 16)
        assert dataclasses.replace(a, batch_size=16) == b  # the one change
    assert {ablation.baselines[f"original+{t}"] for t in ("clip", "adam")} == {"original"}
    assert ablation.baselines["modified-init"] == "modified"
    # one panel of curves per trick: its two directions beside their baselines
    assert [title for title, _ in ablation.panels][:-1] == [trick for trick, _, _ in TRICKS]
    assert ablation.panels[-1][1] == ("original", "original-b64", "modified", "modified-b64")
    for trick, drawn in ablation.panels[:-1]:
        assert f"original+{trick}" in drawn and f"modified-{trick}" in drawn
        assert set(drawn) <= settings
        assert {ablation.baselines[s] for s in drawn if s in ablation.baselines} == {
            "original", "modified"} and {"original", "modified"} <= set(drawn)


def test_twins_are_the_same_run_but_for_the_folder() -> None:
    runs = {f"{c.name}/{r.name}": r for c in CAMPAIGNS.values() for r in c.runs}
    twins = [r for r in runs.values() if r.same_as]
    assert {r.name for r in twins} == {"qmix-s0", "qmix-s1"}
    for run in twins:
        a = TrainConfig(**given_fields(run.command(Path("x"))))
        b = TrainConfig(**given_fields(runs[run.same_as].command(Path("x"))))
        assert a == b and a.lr_decay_unit == "100-episodes"
    # the schedules' base is the old default, explicit, and the target settings keep it
    for name in ("base", "target-20", "tau-0.05"):
        config = TrainConfig(**given_fields(runs[f"schedules/qmix-{name}-s0"].command(Path("x"))))
        assert config.lr_decay_unit == "budget"


def test_a_twin_is_copied_from_its_committed_folder(tmp_path: Path) -> None:
    twin = tmp_path / "results" / "other" / "runs" / "qmix-a-s0"
    (twin / "checkpoints" / "last").mkdir(parents=True)
    (twin / "checkpoints" / "last" / "meta.json").write_text(json.dumps({"steps": 1_600}))
    (twin / "config.json").write_text("{}")
    run = CampaignRun("qmix-s0", "qmix", 0, TINY, steps=1_600, same_as="other/qmix-a-s0")
    results = tmp_path / "results" / "mine"
    assert run_campaign(Campaign("mine", "a twin", (run,)), tmp_path / "runs", results,
                        Path("/nonexistent")) == 0  # no cav-train started
    assert (results / "runs" / "qmix-s0" / "config.json").read_text() == "{}"
    assert finished(results / "runs" / "qmix-s0", 1_600)


def test_a_campaign_trains_keeps_and_reports(tmp_path: Path) -> None:
    run = CampaignRun("qmix-tiny-s0", "qmix", 0, TINY, steps=1_600)
    other = CampaignRun("qmix-other-s0", "qmix", 0, (*TINY, "--lr-decay-unit", "none"),
                        steps=1_600)
    campaign = Campaign("tiny", "two tiny runs", (run, other))
    runs, results = tmp_path / "runs", tmp_path / "results"
    bin_dir = Path(sys.executable).parent
    assert run_campaign(campaign, runs, results, bin_dir) == 0
    kept = results / "runs" / run.name
    assert finished(kept, 1_600)
    assert sorted(p.name for p in kept.iterdir()) == [
        "checkpoints", "config.json", "learning_curve.png", "metrics.csv", "selection.json"]
    assert sorted(p.name for p in (kept / "checkpoints").iterdir()) == ["best", "last"]
    config = json.loads((kept / "config.json").read_text())
    assert config["env"]["initial_speed"] == "random" and config["env"]["road_side"] == "none"
    assert config["schedule"]["done"]["updates"] == config["schedule"]["planned"]["updates"]
    other_config = json.loads((results / "runs" / other.name / "config.json").read_text())
    assert other_config["schedule"]["done"]["lr_end"] == other_config["learner"]["lr"]
    selection = json.loads((kept / "selection.json").read_text())
    assert len(selection["evaluations"]) == 2 and selection["best_index"] in (0, 1)
    # finish_selection applies the rule again, from selection.json or (a run of an earlier
    # version that did not write its per-episode figures there) from the resumable state
    folder = runs / run.name
    document = json.loads((folder / "selection.json").read_text())
    for row in document["evaluations"]:
        row.pop("per_episode")
    (folder / "selection.json").write_text(json.dumps(document))
    assert finish_selection(folder, 3) == document["best_index"]
    again = json.loads((folder / "selection.json").read_text())
    assert all("per_episode" in row for row in again["evaluations"])
    assert finish_selection(folder, 3) == document["best_index"]
    # An earlier evaluation made to dominate on the selection episodes is proposed, and
    # confirmed or not on 3 real episodes of the confirmation block beside the last networks.
    for row in again["evaluations"]:
        if row["index"] == 0:
            row["per_episode"]["rewards"] = [r + 1e4 for r in row["per_episode"]["rewards"]]
    (folder / "selection.json").write_text(json.dumps(again))
    chosen = finish_selection(folder, 3)
    confirmed = json.loads((folder / "selection.json").read_text())
    assert confirmed["proposed_index"] == 0
    record = confirmed["confirmation"]
    assert record["seeds"] == [CONFIRM_FIRST, CONFIRM_FIRST + 2]
    assert record["proposed"]["per_episode"]["seeds"] == list(range(CONFIRM_FIRST,
                                                                    CONFIRM_FIRST + 3))
    assert max(record["proposed"]["per_episode"]["rewards"]) < 1e4  # run, not read
    assert chosen == (0 if record["proposal_dominates"] else 1)
    # Kept runs are not trained again, even with the working folders gone.
    stamp = (kept / "metrics.csv").stat().st_mtime_ns
    for folder in runs.iterdir():
        for path in sorted(folder.rglob("*"), reverse=True):
            path.unlink() if path.is_file() else path.rmdir()
    assert run_campaign(campaign, runs, results, bin_dir) == 0
    assert (kept / "metrics.csv").stat().st_mtime_ns == stamp
    # The report: both checkpoints of both runs on the same held-out episodes.
    table = build(campaign, results, 2_000_000, 2, baseline="qmix-tiny")
    assert [(r["setting"], r["checkpoint"]) for r in table["rows"]] == [
        ("qmix-tiny", "best"), ("qmix-tiny", "last"), ("qmix-other", "best"),
        ("qmix-other", "last")]
    row = table["rows"][2]
    assert row["episodes"] == 2 and "vs_qmix-tiny_avg_speed_mps" in row
    assert row["baseline"] == "qmix-tiny" and row["verdict"] in (
        "better", "worse", "trade", "no difference")
    assert "baseline" not in table["rows"][0]  # the baseline itself
    assert {v["run"] for v in table["best_vs_last"]} == {run.name, other.name}
    cache = sorted((results / "eval").iterdir())
    assert len(cache) == 4
    stamps = [p.stat().st_mtime_ns for p in cache]
    assert build(campaign, results, 2_000_000, 2, baseline="qmix-tiny") == table  # cached
    assert [p.stat().st_mtime_ns for p in cache] == stamps
    assert "| qmix-other | last |" in markdown(table)
    plot_curves(campaign, results, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    # The curves are the runs' own (one seed each: the mean is the run's curve), and panels
    # draw them side by side.
    curves = setting_curves(campaign, results)
    x, y = curve(read_metrics(kept), "eval_reward")
    assert curves["qmix-tiny"]["eval_reward"][0].tolist() == x.tolist()
    assert curves["qmix-tiny"]["eval_reward"][1].tolist() == y.tolist()
    assert curves["qmix-tiny"]["eval_reward"][2] == 1
    paired = Campaign("tiny", "two tiny runs", (run, other),
                      panels=(("a", ("qmix-tiny", "qmix-other")), ("b", ("qmix-other",))))
    plot_curves(paired, results, tmp_path / "panels.png")
    assert (tmp_path / "panels.png").stat().st_size > 10_000
    # the comparisons by panel: each compared setting once, in its first panel
    grouped = build(paired, results, 2_000_000, 2, baseline="qmix-tiny")
    assert grouped["panels"] == [["a", ["qmix-tiny", "qmix-other"]], ["b", ["qmix-other"]]]
    by_panel = [line for line in markdown(grouped).splitlines() if line.startswith("| a |")
                or line.startswith("| b |")]
    assert len(by_panel) == 1 and by_panel[0].startswith("| a | qmix-other | `qmix-tiny` |")


def test_the_seed_interval_pools_the_per_seed_scatter() -> None:
    def compared(setting: str, speed: list[float], collisions: list[float],
                 reward: list[float]) -> dict[str, object]:
        row: dict[str, object] = {"setting": setting, "checkpoint": "last", "baseline": "base"}
        for key, per_seed in (("avg_speed_mps", speed), ("collisions", collisions),
                              ("episode_reward", reward)):
            row[f"vs_base_{key}"] = {"mean": sum(per_seed) / len(per_seed), "ci95": 0.01,
                                     "per_seed": per_seed}
        return row

    rows = [compared("a", [1.0, 3.0], [0.0, 0.2], [10.0, 14.0]),
            compared("b", [0.0, 2.0], [0.1, 0.1], [2.0, 2.0]),
            compared("c", [5.0], [0.0], [30.0]),  # one seed: an interval from the others
            {"setting": "base", "checkpoint": "last"}]
    noise = add_seed_intervals(rows)
    # speed: squares 2 + 2 over 2 dof -> sd 1.414; t(2) = 4.303
    assert noise["last/avg_speed_mps"]["dof"] == 2
    assert noise["last/avg_speed_mps"]["sd"] == pytest.approx(math.sqrt(2.0))
    speed_a = rows[0]["vs_base_avg_speed_mps"]
    assert speed_a["seed_ci95"] == pytest.approx(4.303 * math.sqrt(2.0) / math.sqrt(2.0))
    assert rows[2]["vs_base_avg_speed_mps"]["seed_ci95"] == pytest.approx(4.303 * math.sqrt(2.0))
    # reward: squares 8 + 0 -> sd 2; collisions: 0.02 + 0 -> sd 0.1
    assert noise["last/episode_reward"]["sd"] == pytest.approx(2.0)
    assert noise["last/collisions"]["sd"] == pytest.approx(0.1)
    # a: +12 reward beyond 4.303 * 2 / 1.414 = 6.1, collisions +0.1 within 0.30: better
    assert rows[0]["verdict_seeds"] == "better"
    # b: +2 reward within 6.1: no difference; c: +30 beyond 8.6 with 1 seed: better
    assert rows[1]["verdict_seeds"] == "no difference" and rows[2]["verdict_seeds"] == "better"
    assert "verdict_seeds" not in rows[3]
    # no row of two seeds: no estimate, no seed interval
    lone = [compared("c", [5.0], [0.0], [30.0])]
    assert add_seed_intervals(lone) == {} and "seed_ci95" not in lone[0]["vs_base_collisions"]
