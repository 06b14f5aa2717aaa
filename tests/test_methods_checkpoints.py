"""``cav-report methods`` over the ``best`` and ``last`` checkpoints, without a simulation: the
cells keyed by checkpoint, the paired best-minus-last check on hand-made records, the refusal
of a run trained with another ``initial_speed``, and a cached result from before the moving
speed was recorded run again."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import pytest

import experiments.methods as methods
from cav_nodes.policies import policy_needs
from experiments.methods import (
    METRICS,
    REFERENCES,
    EvalJob,
    RunInfo,
    aggregate,
    best_not_worse,
    check_initial_speed,
    eval_jobs,
    main,
    markdown,
    paired_best_minus_last,
    parse_checkpoints,
    primary_checkpoint,
    run_key,
)
from sim_bridge.config import EnvConfig

T2 = 4.303
"""t_{0.975} with 2 degrees of freedom (three paired episodes)."""
FIRST = 2_000_000
REPO = Path(__file__).resolve().parents[1]


def _record(seed: int, collisions: float = 0.0, speed: float = 10.0, reward: float = 0.0,
            **more: float) -> dict[str, Any]:
    """An episode record holding every key the table reads."""
    record: dict[str, Any] = {key: 1.0 for key, _ in METRICS}
    record.update(seed=seed, collisions=collisions, avg_speed_mps=speed,
                  avg_moving_speed_mps=speed + 1.0, episode_reward=reward, **more)
    return record


def _pairs(best: dict[str, list[float]], last: dict[str, list[float]]
           ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Best's records in seed order, last's in another order (pairing goes by seed)."""
    seeds = [FIRST, FIRST + 1, FIRST + 2]
    best_records = [_record(s, best["collisions"][i], best["speed"][i], best["reward"][i])
                    for i, s in enumerate(seeds)]
    last_records = [_record(s, last["collisions"][i], last["speed"][i], last["reward"][i])
                    for i, s in enumerate(seeds)]
    return best_records, last_records[::-1]


# ------------------------------------------------------------------ the paired check
def test_best_minus_last_is_paired_by_seed_with_its_interval() -> None:
    # differences best - last: collisions [2, 3, 4], speed [1, 2, 3], reward [-3, -4, -5]
    best, last = _pairs({"collisions": [2, 3, 4], "speed": [10, 11, 12], "reward": [7, 6, 5]},
                        {"collisions": [0, 0, 0], "speed": [9, 9, 9], "reward": [10, 10, 10]})
    check = paired_best_minus_last(best, last)
    assert check["episodes"] == 3
    # mean 3, sd 1: half-width t * 1 / sqrt(3)
    assert check["collisions"]["mean"] == pytest.approx(3.0)
    assert check["collisions"]["ci95"] == pytest.approx(T2 / math.sqrt(3))
    assert check["avg_speed_mps"]["mean"] == pytest.approx(2.0)
    assert check["avg_speed_mps"]["ci95"] == pytest.approx(T2 / math.sqrt(3))
    assert check["episode_reward"]["mean"] == pytest.approx(-4.0)
    assert check["episode_reward"]["ci95"] == pytest.approx(T2 / math.sqrt(3))
    # 3 more collisions per episode, beyond the interval (2.48): best is worse
    assert check["best_not_worse"] is False


def test_a_difference_within_the_interval_is_not_worse() -> None:
    # collisions [-1, 0, 2]: mean 1/3, sd sqrt(7/3); reward [-5, 1, 1]: mean -1, sd sqrt(12)
    best, last = _pairs({"collisions": [0, 1, 3], "speed": [10, 10, 10], "reward": [0, 6, 6]},
                        {"collisions": [1, 1, 1], "speed": [10, 10, 10], "reward": [5, 5, 5]})
    check = paired_best_minus_last(best, last)
    assert check["collisions"]["mean"] == pytest.approx(1 / 3)
    assert check["collisions"]["ci95"] == pytest.approx(T2 * math.sqrt(7 / 3) / math.sqrt(3))
    assert check["episode_reward"]["mean"] == pytest.approx(-1.0)
    assert check["episode_reward"]["ci95"] == pytest.approx(T2 * math.sqrt(12) / math.sqrt(3))
    assert check["avg_speed_mps"] == {"mean": 0.0, "ci95": 0.0}
    assert check["best_not_worse"] is True


def test_the_verdict_is_worse_in_either_figure() -> None:
    # the same collisions, a reward lower by 4 +- 2.48: worse
    best, last = _pairs({"collisions": [0, 0, 0], "speed": [10, 10, 10], "reward": [7, 6, 5]},
                        {"collisions": [0, 0, 0], "speed": [10, 10, 10], "reward": [10, 10, 10]})
    check = paired_best_minus_last(best, last)
    assert check["collisions"] == {"mean": 0.0, "ci95": 0.0}
    assert check["episode_reward"]["mean"] == pytest.approx(-4.0)
    assert check["best_not_worse"] is False
    section = "\n".join(methods.best_vs_last_section(
        [{"path": "/runs/qmix-a", "shield": False, **check}], 3))
    assert "| qmix-a | without | 0.00 ± 0.00 | 0.00 ± 0.00 | -4.00 ± 2.48 | no |" in section
    assert "Best worse than last: qmix-a (without the shield)." in section
    # fewer collisions beyond the interval do not buy less reward: worse (neither figure is
    # traded for the other)
    best, last = _pairs({"collisions": [0, 0, 0], "speed": [10, 10, 10], "reward": [7, 6, 5]},
                        {"collisions": [2, 3, 4], "speed": [10, 10, 10], "reward": [10, 10, 10]})
    assert paired_best_minus_last(best, last)["best_not_worse"] is False
    best, last = _pairs({"collisions": [0, 0, 0], "speed": [10, 10, 10], "reward": [10, 11, 9]},
                        {"collisions": [2, 3, 4], "speed": [10, 10, 10], "reward": [10, 10, 10]})
    assert paired_best_minus_last(best, last)["best_not_worse"] is True
    # on the interval's edge is not beyond it
    assert best_not_worse({"mean": 1.0, "ci95": 1.0}, {"mean": -5.0, "ci95": 1.0}) is False
    assert best_not_worse({"mean": 1.0, "ci95": 1.0}, {"mean": -1.0, "ci95": 1.0}) is True
    assert best_not_worse({"mean": 1.5, "ci95": 1.0}, {"mean": 9.0, "ci95": 1.0}) is False
    # episodes paired by seed only: no common seed is an error
    with pytest.raises(ValueError, match="no common episode"):
        paired_best_minus_last([_record(1)], [_record(2)])


# ------------------------------------------------------------------ cells per checkpoint
def _run(tmp_path: Path, seed: int) -> RunInfo:
    return RunInfo(path=tmp_path / f"qmix-paper-d150-s{seed}", variant="qmix", density=150.0,
                   obs="paper", seed=seed, budget=400, trained=400)


def test_the_cells_are_keyed_by_checkpoint(tmp_path: Path) -> None:
    runs = [_run(tmp_path, 0), _run(tmp_path, 1)]
    jobs, index = eval_jobs(runs, [150.0], "warm", tmp_path / "out", FIRST, 3)
    # one cache file per checkpoint and shield setting; best keeps its former name
    run_caches = {(k.split("|")[1], k.split("|")[2]): job.cache.name
                  for k, job in index.items() if k.startswith(f"{runs[0].path}|")}
    assert run_caches == {("best", "True"): "warm-s2000000x3-shield.json",
                          ("best", "False"): "warm-s2000000x3-noshield.json",
                          ("last", "True"): "last-warm-s2000000x3-shield.json",
                          ("last", "False"): "last-warm-s2000000x3-noshield.json"}
    assert index[run_key(runs[1].path, "last", False)].policy == str(
        runs[1].path / "checkpoints" / "last")
    assert len({job.cache for job in jobs}) == len(jobs) == 4 * 2 + 7

    # hand-made results: speed = 10 + seed (best) or 8 + seed (last); best collides once in
    # the second episode of seed 1 with the shield off
    results: dict[Path, dict[str, Any]] = {}
    for job in jobs:
        records = [_record(FIRST + e) for e in range(3)]
        for run in runs:
            for checkpoint, base in (("best", 10.0), ("last", 8.0)):
                for shield in (True, False):
                    if job is index[run_key(run.path, checkpoint, shield)]:
                        records = [_record(FIRST + e, speed=base + run.seed + e,
                                           reward=float(e), collisions=float(
                                               checkpoint == "best" and run.seed == 1
                                               and not shield and e == 1))
                                   for e in range(3)]
        results[job.cache] = {"episodes": records, "speed_series": [], "fuel_series": []}
    summary = aggregate(runs, results, index, [150.0])
    cells = {(c["variant"], c["density"], c["obs"], c["checkpoint"], c["shield"]): c
             for c in summary["cells"]}
    assert set(cells) == {("qmix", 150.0, "paper", ck, sh) for ck in ("best", "last")
                          for sh in (True, False)}
    # a run's mean over its episodes (base + seed + 1), then the mean over seeds
    for (*_, checkpoint, _shield), cell in cells.items():
        base = 10.0 if checkpoint == "best" else 8.0
        per_run = [base + 1.0, base + 2.0]
        assert [r["avg_speed_mps"] for r in cell["runs"]] == pytest.approx(per_run)
        assert cell["figures"]["avg_speed_mps"]["mean"] == pytest.approx(base + 1.5)
        assert cell["figures"]["avg_speed_mps"]["ci95"] == pytest.approx(12.706 * 0.5)
        assert cell["figures"]["avg_moving_speed_mps"]["mean"] == pytest.approx(base + 2.5)
        assert ("best_minus_last" in cell["runs"][0]) == (checkpoint == "best")

    # the paired check: speed best - last is 2 in every episode; seed 1 without the shield
    # collides 1/3 more per episode, sd 1/sqrt(3): within t * 0.577 / sqrt(3) = 1.43
    checks = {(Path(c["path"]).name, c["shield"]): c for c in summary["best_vs_last"]}
    assert set(checks) == {(r.path.name, sh) for r in runs for sh in (True, False)}
    for (name, _shield), check in checks.items():
        assert check["variant"] == "qmix" and check["seed"] == int(name[-1])
        assert check["avg_speed_mps"] == {"mean": pytest.approx(2.0), "ci95": 0.0}
        assert check["episode_reward"] == {"mean": 0.0, "ci95": 0.0}
        assert check["best_not_worse"] is True
    colliding = checks[("qmix-paper-d150-s1", False)]["collisions"]
    assert colliding["mean"] == pytest.approx(1 / 3)
    assert colliding["ci95"] == pytest.approx(T2 * math.sqrt(1 / 3) / math.sqrt(3))
    best_cell = cells[("qmix", 150.0, "paper", "best", False)]
    assert best_cell["runs"][1]["best_minus_last"]["collisions"] == colliding
    json.dumps(summary, allow_nan=False)  # methods.json holds it as it is

    table = markdown(summary, [150.0], "warm", FIRST, 3)
    assert table.count("| `qmix` (best) | paper | 2 | 0.4k (paper 1.5M) |") == 2
    assert table.count("| `qmix` (last) | paper | 2 | 0.4k (paper 1.5M) |") == 2
    assert "| `qmix` (paper, best) | 2 |" in table and "| `qmix` (paper, last) | 2 |" in table
    assert "moving speed m/s" in table and "150: moving speed (no shield)" in table
    section = table.split("## Best against last checkpoint")[1]
    assert "| qmix-paper-d150-s1 | without | 0.33 ± 1.43 | 2.00 ± 0.00 | 0.00 ± 0.00 | yes |" \
        in section
    assert "Best worse than last: none." in section

    # best alone: no last cells, no paired check
    only_best = aggregate(runs, results, index, [150.0], ["best"])
    assert {c["checkpoint"] for c in only_best["cells"]} == {"best"}
    assert only_best["best_vs_last"] == []
    assert "## Best against last" not in markdown(only_best, [150.0], "warm", FIRST, 3)
    for policy in REFERENCES:  # the references are the same either way
        assert any(r["policy"] == policy for r in only_best["references"])


def test_the_checkpoints_option(tmp_path: Path, capsys) -> None:
    assert parse_checkpoints("best,last") == ["best", "last"]
    assert parse_checkpoints("last, best,last") == ["last", "best"]
    assert primary_checkpoint(["last", "best"]) == "best"
    assert primary_checkpoint(["last"]) == "last"
    for bad in ("final", ",", "best,latest"):
        with pytest.raises(ValueError, match="--checkpoints"):
            parse_checkpoints(bad)
    assert main(["methods", "--runs", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--checkpoints", "best,final"]) == 2
    assert "--checkpoints 'best,final' must name some of best, last" in capsys.readouterr().err


# ------------------------------------------------------------------ initial_speed
def _fake_run(runs: Path, name: str, env: dict[str, Any]) -> Path:
    """A finished run folder as :func:`read_run` reads it (no weights: it is never run)."""
    folder = runs / name
    (folder / "checkpoints" / "best").mkdir(parents=True)
    (folder / "checkpoints" / "last").mkdir(parents=True)
    (folder / "checkpoints" / "last" / "meta.json").write_text(json.dumps({"steps": 400}))
    config = {"train": {"variant": "qmix", "density": 150.0, "seed": 0, "steps": 400},
              "env": {"obs": "paper", **env}}
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def test_a_run_trained_with_another_initial_speed_is_refused(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    runs, out = tmp_path / "runs", tmp_path / "out"
    random_run = _fake_run(runs, "qmix-paper-d150-s0", {"initial_speed": "random"})
    assert main(["methods", "--runs", str(runs), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(random_run) in err and "initial_speed=random" in err
    assert "evaluation's initial_speed=rest" in err and "--set initial_speed=random" in err
    assert not out.exists()  # refused before anything ran or was written

    # a run whose config has no initial_speed was trained at rest
    rest_run = _fake_run(tmp_path / "other", "qmix-paper-d150-s0", {})
    [found] = methods.discover_runs(tmp_path / "other")[0]
    assert found.initial_speed == "rest"
    check_initial_speed([found], {})
    check_initial_speed([found], {"initial_speed": "rest"})
    with pytest.raises(ValueError, match=str(rest_run)):
        check_initial_speed([found], {"initial_speed": "random"})
    assert main(["methods", "--runs", str(tmp_path / "other"), "--out", str(out),
                 "--set", "initial_speed=random"]) == 2
    assert "--set initial_speed=rest" in capsys.readouterr().err
    [random_found] = methods.discover_runs(runs)[0]
    check_initial_speed([random_found], {"initial_speed": "random"})

    # with --train, refused before any training starts
    def no_training(*_: Any, **__: Any) -> None:
        raise AssertionError("trained despite a refused run")

    monkeypatch.setattr(methods, "train_grid", no_training)
    assert main(["methods", "--runs", str(runs), "--out", str(out), "--train", "--variants",
                 "qmix", "--densities", "150", "--obs", "paper", "--seeds", "1"]) == 2
    assert str(random_run) in capsys.readouterr().err


# ------------------------------------------------------------------ the cache
def test_a_cached_result_lacking_the_moving_speed_is_stale(tmp_path: Path) -> None:
    needs = policy_needs("sumo")
    config = EnvConfig.from_kwargs(density=150.0, cav_driver=needs.cav_driver,
                                   **needs.scenario_overrides).as_dict()
    job = EvalJob("sumo", 150.0, True, (), tmp_path / "refs" / "sumo-d150-warm.json")
    assert methods._cached(job) is None  # nothing cached
    job.cache.parent.mkdir()
    result = {"policy": "sumo", "config": config, "policy_sha1": None,
              "episodes": [_record(FIRST), _record(FIRST + 1)]}
    job.cache.write_text(json.dumps(result))
    assert methods._cached(job) == result
    del result["episodes"][1]["avg_moving_speed_mps"]  # from before it was recorded
    job.cache.write_text(json.dumps(result))
    assert methods._cached(job) is None
    result["episodes"][1]["avg_moving_speed_mps"] = 3.0
    del result["episodes"][0]["episode_reward"]  # the paired check needs it too
    job.cache.write_text(json.dumps(result))
    assert methods._cached(job) is None


def test_the_same_weights_in_the_same_scenario_run_once(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a run's best that is its last: one evaluation, cached under both names
    best, last = (tmp_path / "run" / "checkpoints" / n for n in ("best", "last"))
    for folder in (best, last):
        shutil.copytree(REPO / "policies" / "qmix-150", folder)
    overrides = (("episode_steps", 20), ("obs", "paper"), ("road_side", "none"))
    jobs = [EvalJob(str(folder), 150.0, False, overrides, tmp_path / "eval" / f"{name}.json")
            for folder, name in ((best, "best"), (last, "last"))]
    results = methods.run_jobs(jobs, FIRST, 1, workers=1)
    assert "1 evaluations of 1 episodes to run" in capsys.readouterr().err
    a, b = (results[job.cache] for job in jobs)
    assert a["episodes"] == b["episodes"] and b["same_weights_as"] == str(best)
    assert json.loads(jobs[1].cache.read_text())["episodes"] == a["episodes"]
    assert methods._cached(jobs[1]) is not None  # the copy is a valid cache of last
