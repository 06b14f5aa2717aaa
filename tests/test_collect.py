"""Collectors: the same jobs give the same episodes in local processes and in Ray actors, and an
evaluation split over collectors gives the records of one serial run."""

from __future__ import annotations

import numpy as np
import pytest

from cav_nodes.agent_net import AgentNetConfig, untrained_network
from sim_bridge.config import EnvConfig
from training.collect import CollectorSpec, Job, LocalPool, RayPool, Result, export_weights
from training.rollout import run_episodes

pytestmark = pytest.mark.sumo

SPEC = CollectorSpec(150.0, {"episode_steps": 60}, AgentNetConfig().as_dict())
JOBS = [Job("train", seed, 0, epsilon=eps) for seed, eps in ((3, 1.0), (4, 0.3), (5, 0.0),
                                                             (6, 0.5))]
EVAL = [Job("eval", 100, 0, count=2, tag=1), Job("eval", 102, 0, count=1, tag=1)]


def _run(pool, jobs: list[Job]) -> dict[tuple[str, int], Result]:
    """Every job through ``pool`` (alternating collectors), results by (kind, seed)."""
    weights = export_weights(untrained_network(5))
    try:
        for k, job in enumerate(jobs):
            pool.submit(k % pool.size, job, weights if k < pool.size else None)
        results: dict[tuple[str, int], Result] = {}
        while len(results) < len(jobs):
            for _, result in pool.poll(1.0):
                results[(result.job.kind, result.job.seed)] = result
        return results
    finally:
        pool.close()


def _same_episode(a, b) -> None:
    for name in ("obs", "avail", "actions", "fallback", "reward", "collisions", "vehicles"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.seed, a.terminated, a.truncated) == (b.seed, b.terminated, b.truncated)


def test_local_processes_and_ray_actors_give_the_same_episodes_for_the_same_jobs() -> None:
    pytest.importorskip("ray")
    local = _run(LocalPool(2, SPEC), JOBS + EVAL)
    remote = _run(RayPool(2, SPEC), JOBS + EVAL)
    assert local.keys() == remote.keys() == {(j.kind, j.seed) for j in JOBS + EVAL}
    for job in JOBS:
        a, b = local[("train", job.seed)], remote[("train", job.seed)]
        _same_episode(a.episode, b.episode)
        assert a.summary == b.summary
        assert a.episode.length == 60
    explored = local[("train", 3)].episode.actions
    greedy = local[("train", 5)].episode.actions
    assert not np.array_equal(explored, greedy)  # the jobs differ, so the check can fail
    for job in EVAL:
        assert local[("eval", job.seed)].records == remote[("eval", job.seed)].records

    # The evaluation split over two collectors is one serial run of the same greedy network.
    from cav_nodes.policies import NetworkTeam

    config = EnvConfig.from_kwargs(episode_steps=60, terminate_on_collision=False)
    serial = run_episodes(NetworkTeam(untrained_network(5), 8, 0.0), 3, 100, config)
    split = local[("eval", 100)].records + local[("eval", 102)].records
    assert [r["seed"] for r in split] == [100, 101, 102]
    assert split == serial


def test_cav_eval_on_ray_gives_the_records_of_a_serial_run(tmp_path) -> None:
    pytest.importorskip("ray")
    import json

    from experiments.evaluate import main as eval_main

    common = ["--policy", "untrained", "--network-seed", "2", "--episodes", "3", "--seed", "40",
              "--set", "episode_steps=50"]
    assert eval_main([*common, "--json", str(tmp_path / "serial.json")]) == 0
    assert eval_main([*common, "--ray", "--workers", "2",
                      "--json", str(tmp_path / "ray.json")]) == 0
    serial = json.loads((tmp_path / "serial.json").read_text())
    on_ray = json.loads((tmp_path / "ray.json").read_text())
    assert [e["seed"] for e in on_ray["episodes"]] == [40, 41, 42]
    assert on_ray["episodes"] == serial["episodes"] and on_ray["mean"] == serial["mean"]


def test_cav_train_with_ray_collectors_writes_a_run(tmp_path) -> None:
    pytest.importorskip("ray")
    import csv

    from training.train import main as train_main

    out = tmp_path / "run"
    assert train_main(["--steps", "400", "--workers", "2", "--ray", "--batch-size", "2",
                       "--eval-every", "4", "--eval-episodes", "2", "--confirm-episodes", "2",
                       "--out", str(out),
                       "--set", "episode_steps=40"]) == 0
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert sum(r["episode_reward"] != "" for r in rows) == 10
    assert [int(r["episode"]) for r in rows if r["eval_reward"] != ""] == [4, 8, 10]
    assert (out / "checkpoints" / "best" / "model.safetensors").exists()
