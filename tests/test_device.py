"""``cav-train --device``: the learner on the CPU or a CUDA GPU.

On every machine: the device names resolve as documented (a clear error for ``cuda`` where
PyTorch sees none), a learner placed on the CPU explicitly is the learner of before (the same
weights after the same updates), and a real run records its device in ``config.json``. Where
``torch.cuda.is_available()``: the CPU and CUDA learners (QMIX's fused recurrence with its
hand-written backward, the mixer, the Q(lambda) targets; PPO's actor and critic) give the same
losses and gradients within 1e-4, and a CUDA-trained checkpoint is a CPU file the nodes load.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cav_nodes.agent_net import AgentNetConfig
from cav_nodes.checkpoint import load_checkpoint
from msgs_schema.actions import NOOP_ACTION
from tests.test_learner_fused import random_episode
from training.config import parse_args
from training.device import DEVICES, resolve_device
from training.learner import Learner, LearnerConfig
from training.ppo import PPOConfig, PPOLearner
from training.replay import collate
from training.train import main as train_main

SMALL = AgentNetConfig(obs_dim=6, n_actions=7, n_agents=4, hidden_dim=32)
CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device (torch.cuda.is_available())")
TOL = {"rtol": 1e-4, "atol": 1e-4}


def ppo_episodes(count: int = 4, length: int = 25) -> list:
    """Episodes whose taken actions were available, the no-op always (what an empty slot takes),
    so that every log-probability is finite, as in collected episodes."""
    episodes = []
    for k in range(count):
        episode = random_episode(np.random.default_rng(k), length, SMALL)
        steps, slots = np.nonzero(episode.actions >= 0)
        episode.avail[steps, slots, episode.actions[steps, slots]] = 1
        episode.avail[..., NOOP_ACTION] = 1
        episodes.append(episode)
    return episodes


def batch_of(seed: int, episodes: int = 6, length: int = 30):
    rng = np.random.default_rng(seed)
    return collate([random_episode(rng, length - 3 * (k % 3), SMALL) for k in range(episodes)])


def test_device_names_resolve_and_cuda_without_a_gpu_is_a_clear_error() -> None:
    assert DEVICES == ("auto", "cpu", "cuda")
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if CUDA else "cpu")
    with pytest.raises(ValueError, match="must be one of"):
        resolve_device("tpu")
    if not CUDA:
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")
    assert parse_args([]).device == "auto"
    assert parse_args(["--device", "cpu"]).device == "cpu"
    with pytest.raises(ValueError, match="--device 'gpu'"):
        parse_args(["--device", "gpu"])


@pytest.mark.parametrize("recipe", ["qmix", "mappo"])
def test_a_learner_placed_on_the_cpu_is_the_learner_of_before(recipe: str) -> None:
    """``device='cpu'`` adds nothing: the same numbers, update for update, as a learner built
    without a device (the code before the option)."""
    batch = batch_of(0)
    episodes = ppo_episodes()
    learners = []
    for kwargs in ({}, {"device": "cpu"}):
        if recipe == "qmix":
            learner = Learner(LearnerConfig(), SMALL, seed=5, **kwargs)
            for _ in range(3):
                learner.update(batch)
        else:
            learner = PPOLearner(PPOConfig(rollout_episodes=4, minibatch_episodes=2), SMALL,
                                 seed=5, **kwargs)
            for _ in range(2):
                learner.update(episodes)
        learners.append(learner)
    before, placed = (dict(learner.agent.state_dict()) for learner in learners)
    assert placed.keys() == before.keys()
    for key in before:
        assert placed[key].device.type == "cpu" and torch.isfinite(before[key]).all()
        assert placed[key].equal(before[key]), key


@pytest.mark.sumo
def test_a_run_records_its_device_and_cpu_is_the_run_without_the_flag(tmp_path: Path) -> None:
    """``--device cpu`` and no flag at all (``auto``, the CPU on a machine without CUDA) give
    the same run: the same weights and the same figures, row for row."""
    argv = ["--steps", "320", "--workers", "1", "--batch-size", "2", "--eval-every", "4",
            "--eval-episodes", "1",
            "--confirm-episodes", "2", "--seed", "1", "--set", "episode_steps=40"]
    cpu, plain = tmp_path / "cpu", tmp_path / "plain"
    assert train_main([*argv, "--device", "cpu", "--out", str(cpu)]) == 0
    config = json.loads((cpu / "config.json").read_text())
    assert config["train"]["device"] == "cpu" and config["device"] == "cpu"
    checkpoint = load_checkpoint(cpu / "checkpoints" / "last")
    assert all(t.device.type == "cpu" for t in checkpoint.agent.state_dict().values())
    if CUDA:
        return  # there ``auto`` is the GPU: the CUDA tests below compare it
    assert train_main([*argv, "--out", str(plain)]) == 0
    assert json.loads((plain / "config.json").read_text())["device"] == "cpu"
    for name in ("best", "last"):
        left = load_checkpoint(cpu / "checkpoints" / name).agent.state_dict()
        right = load_checkpoint(plain / "checkpoints" / name).agent.state_dict()
        assert all(left[k].equal(right[k]) for k in left), name

    def figures(run: Path) -> list[list[str]]:
        lines = (run / "metrics.csv").read_text().splitlines()
        return sorted(line.split(",")[:-1] for line in lines)  # wall_s aside

    assert figures(cpu) == figures(plain)


# ------------------------------------------------------------------ where CUDA is available
def _value_loss_and_grads(device: str) -> tuple[torch.Tensor, list[torch.Tensor]]:
    learner = Learner(LearnerConfig(), SMALL, seed=11, device=device)
    loss, _ = learner.loss(batch_of(1))
    loss.backward()
    return loss.detach().cpu(), [p.grad.detach().cpu() for p in learner.params]


@needs_cuda
def test_cuda_and_cpu_value_learners_agree_on_loss_and_gradients() -> None:
    cpu_loss, cpu_grads = _value_loss_and_grads("cpu")
    gpu_loss, gpu_grads = _value_loss_and_grads("cuda")
    torch.testing.assert_close(gpu_loss, cpu_loss, **TOL)
    for gpu, cpu in zip(gpu_grads, cpu_grads, strict=True):
        torch.testing.assert_close(gpu, cpu, **TOL)


@needs_cuda
def test_cuda_and_cpu_ppo_learners_agree_on_losses_and_gradients() -> None:
    episodes = ppo_episodes()
    results = []
    for device in ("cpu", "cuda"):
        learner = PPOLearner(PPOConfig(rollout_episodes=4, minibatch_episodes=2), SMALL,
                             seed=3, device=device)
        rollout = learner.prepare(episodes)
        loss, parts = learner.losses(rollout)
        loss.backward()
        results.append((loss.detach().cpu(), {k: v.detach().cpu() for k, v in parts.items()},
                        [p.grad.detach().cpu() for p in learner.params]))
    (cpu_loss, cpu_parts, cpu_grads), (gpu_loss, gpu_parts, gpu_grads) = results
    torch.testing.assert_close(gpu_loss, cpu_loss, **TOL)
    for key in cpu_parts:
        torch.testing.assert_close(gpu_parts[key], cpu_parts[key], **TOL)
    for gpu, cpu in zip(gpu_grads, cpu_grads, strict=True):
        torch.testing.assert_close(gpu, cpu, **TOL)


@needs_cuda
def test_cuda_updates_track_the_cpu_ones() -> None:
    batch = batch_of(2)
    learners = [Learner(LearnerConfig(), SMALL, seed=4, device=d) for d in ("cpu", "cuda")]
    for _ in range(3):
        stats = [learner.update(batch) for learner in learners]
        assert stats[1]["loss"] == pytest.approx(stats[0]["loss"], rel=1e-4, abs=1e-4)
    cpu, gpu = (dict(learner.agent.state_dict()) for learner in learners)
    for key in cpu:
        torch.testing.assert_close(gpu[key].cpu(), cpu[key], **TOL)


@pytest.mark.sumo
def test_the_benchmark_stops_its_run_at_the_time_limit_with_a_resumable_state(
    tmp_path: Path,
) -> None:
    """``cav-bench train --time-limit``: a budget that cannot finish is stopped the way Ctrl-C
    stops it (exit 130, a resumable state) and measured as far as it got."""
    from bench.train import timed_run

    out = tmp_path / "run"
    run = timed_run(1_500_000, 1, out, extra=(
        "--batch-size", "2", "--eval-every", "0", "--eval-episodes", "1",
        "--set", "episode_steps=40", "--device", "cpu"), time_limit_s=25.0)
    assert run["stopped"] == 1.0
    assert 0 < run["steps"] < 1_500_000 and run["late_rate"] > 0
    assert (out / "state" / "state.json").is_file()
    assert json.loads((out / "config.json").read_text())["device"] == "cpu"
