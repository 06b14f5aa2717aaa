"""``cav-train --init-bags`` (issue 32): from bags the stack recorded to a network that does what
the vehicles did there, the lineage of a policy learned from recorded episodes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from cav_core.seeds import training_seed
from training.config import TrainConfig

REWARD = ("--set", "reward=team", "--set", "alpha_collision=200")


def test_init_bags_is_refused_where_it_does_not_apply() -> None:
    with pytest.raises(ValueError, match="on policy"):
        TrainConfig(variant="mappo", init_bags="bags/")
    with pytest.raises(ValueError, match="--init-bags"):
        TrainConfig(init_bags="bags/", init_from="accelerate")
    with pytest.raises(ValueError, match="--init-bags"):
        TrainConfig(init_bags="bags/", source="bags", bags="bags/")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short episodes of the stack under the zone road side, obs=v2v, recorded."""
    from tests.ros_helpers import PATIENT, fresh_domain_id, launch_argv, process_group, ros_env

    folder = tmp_path_factory.mktemp("init-bags")
    bag = folder / "bags" / "zones-v2v"
    domain = fresh_domain_id()
    argv = launch_argv(*PATIENT, "--episodes", "2", "--seed", str(training_seed(7, 0)),
                       "--training-collection", "--policy", "accelerate", "--density", "300",
                       "--set", "obs=v2v", "--set", "episode_steps=60", *REWARD,
                       "--record", str(bag), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    return bag.parent


def _train(out: Path, bags: Path, *extra: str) -> int:
    import subprocess

    argv = [sys.executable, "-m", "training.train", "--init-bags", str(bags), "--steps", "120",
            "--seed", "0", "--density", "300", "--set", "obs=v2v", "--set", "road_side=none",
            "--set", "episode_steps=60", "--eval-every", "0", "--eval-episodes", "1",
            "--workers", "1", "--out", str(out), *extra]
    return subprocess.run(argv, timeout=600).returncode


@pytest.mark.ros
@pytest.mark.sumo
def test_a_network_learns_what_the_recorded_vehicles_did(recorded: Path, tmp_path: Path) -> None:
    import torch

    from bags.decode import read_bags
    from cav_nodes.agent_net import AgentNetConfig
    from training.imitate import agreement
    from training.learner import Learner, LearnerConfig

    out = tmp_path / "run"
    assert _train(out, recorded, *REWARD, "--init-updates", "60") == 0
    report = json.loads((out / "init.json").read_text())
    assert report["rule"] == f"bags:{recorded}" and report["updates"] == 60
    episodes = [e for c in read_bags(recorded) for e in c.episodes]
    assert sorted(report["fit_seeds"]) == sorted(e.seed for e in episodes)
    spec = read_bags(recorded)[0].spec
    torch.manual_seed(0)
    untrained = Learner(LearnerConfig(), AgentNetConfig(obs_dim=spec.obs_dim), seed=0)
    # the fit moves the network towards the recorded actions
    assert report["agreement_fit"] > agreement(untrained, episodes, spec) + 0.2
    assert report["agreement_fit"] > 0.6
    meta = json.loads((out / "checkpoints" / "init" / "meta.json").read_text())
    assert meta["init_bags"] == str(recorded)
    # the run's checkpoints are of the run's scenario: no road side, the v2v observation
    from experiments.evaluate import evaluate_policy

    result = evaluate_policy(str(out / "checkpoints" / "init"), 300.0,
                             {"road_side": "none", "episode_steps": 60}, 1000, 1)
    assert result["config"]["road_side"] == "none" and len(result["episodes"]) == 1


@pytest.mark.ros
@pytest.mark.sumo
def test_bags_of_another_reward_or_observation_are_refused(recorded: Path,
                                                         tmp_path: Path) -> None:
    assert _train(tmp_path / "a", recorded) == 1  # recorded with the team reward, run: paper
    assert not (tmp_path / "a").exists()
    assert _train(tmp_path / "b", recorded, *REWARD, "--set", "obs=paper") in (1, 2)
    assert not (tmp_path / "b").exists()
