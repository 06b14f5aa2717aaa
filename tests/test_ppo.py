"""PPO (``mappo``, ``ippo``): GAE and the clipped losses against hand computations, the masked
softmax, the value normalisation, learning a cooperative matrix game, and the trainer, the
checkpoint and the CAV nodes with a PPO actor."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cav_nodes.agent_net import AgentNetConfig, sample_masked
from cav_nodes.policies import NetworkPolicy, NetworkTeam
from msgs_schema.episode import Episode
from training.ppo import (
    PPOConfig,
    PPOLearner,
    ValueNorm,
    clipped_policy_loss,
    clipped_value_loss,
    gae,
    masked_entropy,
    masked_log_probs,
)


# ------------------------------------------------------------------------ pure pieces
def test_gae_matches_a_hand_computation_with_truncation_termination_and_padding() -> None:
    """Episode A is cut by the step limit after 2 transitions (it bootstraps from V(s_2)) and
    padded to 3; episode B terminates at its third transition (no bootstrap). gamma = lambda =
    0.5, so gamma * lambda = 0.25."""
    rewards = torch.tensor([[1.0, 2.0, 0.0], [1.0, 0.0, 3.0]])
    values = torch.tensor([[0.5, 1.0, 4.0, 9.0], [1.0, 2.0, 1.0, 7.0]])  # 9, 7: never used
    terminated = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    filled = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    advantages, returns = gae(rewards, values, terminated, filled, gamma=0.5, lam=0.5)
    # A: delta_1 = 2 + 0.5 * 4 - 1 = 3;  delta_0 = 1 + 0.5 * 1 - 0.5 = 1;  A_0 = 1 + 0.25 * 3
    # B: delta_2 = 3 - 1 = 2;  delta_1 = 0 + 0.5 * 1 - 2 = -1.5, A_1 = -1.5 + 0.25 * 2 = -1;
    #    delta_0 = 1 + 0.5 * 2 - 1 = 1, A_0 = 1 + 0.25 * -1 = 0.75
    assert torch.allclose(advantages, torch.tensor([[1.75, 3.0, 0.0], [0.75, -1.0, 2.0]]))
    assert torch.allclose(returns, torch.tensor([[2.25, 4.0, 0.0], [1.75, 1.0, 3.0]]))
    # lambda = 1: the advantages are the discounted returns minus the values
    advantages, returns = gae(rewards, values, terminated, filled, gamma=0.5, lam=1.0)
    assert torch.allclose(returns[1], torch.tensor([1.0 + 0.5 * 0.0 + 0.25 * 3.0, 1.5, 3.0]))
    assert torch.allclose(returns[0, :2], torch.tensor([1.0 + 0.5 * 2.0 + 0.25 * 4.0,
                                                        2.0 + 0.5 * 4.0]))
    with pytest.raises(ValueError, match=r"\(R, T\+1\)"):
        gae(rewards, values[:, :3], terminated, filled, 0.5, 0.5)


def test_clipped_losses_match_a_hand_computation() -> None:
    ratios = torch.tensor([1.5, 0.5, 1.1, 0.7])
    old = torch.tensor([-1.0, -2.0, -0.5, -1.5])
    new = (old + ratios.log()).requires_grad_()
    advantages = torch.tensor([2.0, 2.0, -1.0, -1.0])
    weights = torch.tensor([1.0, 1.0, 1.0, 0.0])  # the last entry is not a decision
    loss, info = clipped_policy_loss(new, old, advantages, weights, clip=0.2)
    # min(r A, clip(r) A): 1.5*2 vs 1.2*2 -> 2.4; 0.5*2 vs 0.8*2 -> 1.0; 1.1*-1 both -> -1.1
    assert loss.item() == pytest.approx(-(2.4 + 1.0 - 1.1) / 3)
    assert info["clip_fraction"].item() == pytest.approx(2 / 3)
    kl = [(r - 1) - math.log(r) for r in (1.5, 0.5, 1.1)]
    assert info["approx_kl"].item() == pytest.approx(sum(kl) / 3, rel=1e-5)
    loss.backward()
    # d/dlogp of -r A / 3 = -r A / 3 where the unclipped term is the minimum, 0 where clipped
    assert torch.allclose(new.grad, torch.tensor([0.0, -1.0 / 3, 1.1 / 3, 0.0]), atol=1e-6)

    values = torch.tensor([1.0, 3.0])
    old_values, targets = torch.tensor([2.0, 2.0]), torch.tensor([0.0, 2.5])
    # e0: (1-0)^2 = 1 vs clipped 2 - 0.5 = 1.5 -> 2.25; e1: (3-2.5)^2 vs (2.5-2.5)^2 -> 0.25
    value_loss = clipped_value_loss(values, old_values, targets, torch.ones(2), clip=0.5)
    assert value_loss.item() == pytest.approx(0.5 * (2.25 + 0.25) / 2)
    plain = clipped_value_loss(values, old_values, targets, torch.ones(2), clip=0.0)
    assert plain.item() == pytest.approx(0.5 * (1.0 + 0.25) / 2)


def test_masked_softmax_log_probs_entropy_and_sampling() -> None:
    logits = torch.tensor([[0.0, 0.0, 0.0, 5.0], [1.0, 2.0, 3.0, 4.0]])
    avail = torch.tensor([[1, 1, 1, 0], [0, 0, 1, 0]])
    log_probs = masked_log_probs(logits, avail)
    assert torch.allclose(log_probs[0, :3], torch.full((3,), -math.log(3)))
    assert log_probs[0, 3] == float("-inf") and log_probs[1, 2] == 0.0
    assert torch.allclose(masked_entropy(log_probs), torch.tensor([math.log(3), 0.0]))

    rng = np.random.default_rng(0)
    weights = np.array([0.0, math.log(2.0), math.log(3.0), 9.0, 0.0, 0.0, 0.0])
    mask = np.array([1, 1, 1, 0, 0, 0, 0])
    draws = np.bincount([sample_masked(weights, mask, rng) for _ in range(6000)], minlength=7)
    assert draws[3:].sum() == 0  # never an unavailable action
    assert np.allclose(draws[:3] / 6000, [1 / 6, 2 / 6, 3 / 6], atol=0.02)
    with pytest.raises(ValueError, match="two ways to explore"):
        NetworkTeam(PPOLearner(PPOConfig()).agent, epsilon=0.1, sample=True)


def test_value_norm_tracks_the_exact_mean_and_variance() -> None:
    norm = ValueNorm()
    chunks = [torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0]), torch.arange(50.0)]
    for chunk in chunks:
        norm.update(chunk)
    everything = torch.cat(chunks).double()
    assert norm.mean.item() == pytest.approx(everything.mean().item())
    assert norm.var.item() == pytest.approx(everything.var(unbiased=False).item())
    x = torch.tensor([0.5, 7.0])
    assert torch.allclose(norm.denormalise(norm.normalise(x)), x)


# ------------------------------------------------------------------------ a matrix game
PAYOFF = np.array([[10.0, -5.0, 0.0], [-5.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
"""A cooperative game of two agents with three actions each: the team reward of the joint action.
(0, 0) is the optimum; (1, 1) and (2, 2) are the traps a miscoordinated pair settles in."""


def _game_episode(team: NetworkTeam, seed: int) -> Episode:
    obs = np.zeros((2, 2, 3), np.float32)
    obs[..., 0] = 1.0
    avail = np.zeros((2, 2, 7), np.int8)
    avail[..., :3] = 1
    team.reset(seed)
    actions = team.act(list(obs[0]), list(avail[0]), ["a", "b"])
    return Episode(seed=seed, obs=obs, avail=avail, actions=np.array([actions]),
                   fallback=np.zeros((1, 2), bool),
                   reward=np.array([PAYOFF[actions[0], actions[1]]]),
                   collisions=np.zeros(1, np.int64),
                   vehicles=np.array([["a", "b"], ["a", "b"]], dtype=object),
                   terminated=True, truncated=False)


@pytest.mark.parametrize("variant", ["mappo", "ippo"])
def test_ppo_learns_a_cooperative_matrix_game(variant: str) -> None:
    learner = PPOLearner(PPOConfig(variant=variant, rollout_episodes=32, minibatch_episodes=8,
                                   lr=1e-3, anneal_lr=False),
                         AgentNetConfig(obs_dim=3, n_agents=2), seed=1)
    team = NetworkTeam(learner.agent, 2, sample=True)
    first = [_game_episode(team, k) for k in range(200)]
    seed = 200
    for _ in range(40):
        episodes = [_game_episode(team, seed + k) for k in range(32)]
        seed += 32
        learner.update(episodes)
    last = [_game_episode(team, seed + k) for k in range(200)]
    mean_first = np.mean([e.reward[0] for e in first])
    mean_last = np.mean([e.reward[0] for e in last])
    assert mean_first < 3.0 < 9.0 < mean_last, (mean_first, mean_last)
    from training.replay import collate

    greedy = learner.greedy_actions(collate(last[:1]))[0, 0]
    assert greedy.tolist() == [0, 0]


# ------------------------------------------------------------------------ the trainer
def _ppo_run(out: Path, variant: str = "mappo", *extra: str) -> int:
    from training.train import main as train_main

    return train_main(["--variant", variant, "--steps", "640", "--workers", "2",
                       "--eval-every", "8", "--eval-episodes", "2",
                       "--confirm-episodes", "2", "--out", str(out),
                       "--seed", "2", "--set", "episode_steps=40",
                       "--learner-set", "rollout_episodes=4",
                       "--learner-set", "minibatch_episodes=2", *extra])


@pytest.mark.sumo
def test_a_tiny_mappo_run_writes_its_folder_checkpoints_and_resumes(tmp_path: Path) -> None:
    from cav_nodes.checkpoint import load_checkpoint
    from experiments.evaluate import main as eval_main

    out = tmp_path / "run"
    assert _ppo_run(out) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["variant"] == "mappo"
    assert config["learner"]["gae_lambda"] == 0.95 and config["learner"]["total_rollouts"] == 4
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    train_rows = [r for r in rows if r["episode_reward"] != ""]
    assert len(train_rows) == 16 and int(train_rows[-1]["env_steps"]) == 640
    assert int(train_rows[-1]["updates"]) == 4 * 4 * 2  # rollouts x epochs x minibatches
    assert [int(r["episode"]) for r in rows if r["eval_reward"] != ""] == [8, 16]
    assert float(train_rows[-1]["learning_rate"]) == pytest.approx(0.0)  # 3e-4 -> 0
    checkpoint = load_checkpoint(out / "checkpoints" / "last")
    assert checkpoint.meta["variant"] == "mappo"
    assert checkpoint.mixer_state["norm.count"].item() > 0  # the critic with its statistics
    report = tmp_path / "eval.json"
    assert eval_main(["--policy", str(out / "checkpoints" / "best"), "--episodes", "1",
                      "--set", "episode_steps=40", "--json", str(report)]) == 0
    assert json.loads(report.read_text())["episodes"][0]["steps"] == 40

    # resumed when finished: the run is done, nothing is added (tests/test_resume.py stops and
    # resumes a run midway); warm-started: a new run from the checkpoint's actor and critic
    assert _ppo_run(out, "mappo", "--resume", str(out / "checkpoints" / "last")) == 0
    assert list(csv.DictReader((out / "metrics.csv").open())) == rows
    warm = tmp_path / "warm"
    assert _ppo_run(warm, "mappo", "--warm-start", str(out / "checkpoints" / "last")) == 0
    warm_rows = list(csv.DictReader((warm / "metrics.csv").open()))
    assert len([r for r in warm_rows if r["episode_reward"] != ""]) == 16
    assert json.loads((warm / "config.json").read_text())["train"]["warm_start"] == str(
        out / "checkpoints" / "last")


@pytest.mark.sumo
def test_the_rollout_ratio_starts_at_one_on_collected_episodes() -> None:
    """The collectors' NumPy forward and the learner's unroll agree: before any step the PPO
    ratio of every decision of real sampled episodes is 1 (no clipping, KL 0), and the per-slot
    node policy samples the same actions as the batched collector team."""
    from cav_nodes.policies import TeamPolicy
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv
    from training.rollout import collect_episode

    learner = PPOLearner(PPOConfig(variant="ippo"), seed=3)
    env = IntersectionEnv(EnvConfig.from_kwargs(episode_steps=60, warmup_steps=100))
    try:
        batched = [collect_episode(env, NetworkTeam(learner.agent, sample=True), 40 + k)
                   for k in range(2)]
        nodes = TeamPolicy([NetworkPolicy(learner.agent, s, sample=True) for s in range(8)])
        per_slot = collect_episode(env, nodes, 40)
    finally:
        env.close()
    assert per_slot.equals(batched[0]) == []
    rollout = learner.prepare(batched)
    assert rollout.decisions.sum() > 100
    with torch.no_grad():
        _, parts = learner.losses(rollout)
    assert parts["approx_kl"].item() < 1e-6 and parts["clip_fraction"].item() == 0.0


def test_ppo_inputs_are_checked_before_anything_runs(tmp_path: Path, capsys) -> None:
    from training.train import main as train_main

    out = tmp_path / "never"
    assert train_main(["--variant", "mappo", "--source", "bags", "--bags", str(tmp_path),
                       "--out", str(out)]) == 2
    assert "learns on policy" in capsys.readouterr().err
    assert train_main(["--variant", "ippo", "--learner-set", "td_lambda=0.4",
                       "--out", str(out)]) == 2
    assert "td_lambda" in capsys.readouterr().err
    assert train_main(["--variant", "qmix", "--learner-set", "clip=0.2", "--out", str(out)]) == 2
    assert "clip" in capsys.readouterr().err
    assert train_main(["--variant", "mappo", "--learner-set", "epochs=0", "--out", str(out)]) == 2
    assert "epochs=0" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.ros
@pytest.mark.sumo
def test_a_mappo_checkpoint_drives_the_cav_nodes_greedily(tmp_path: Path) -> None:
    """The eight CAV node processes load a ``mappo`` checkpoint and drive a lockstep episode
    without a fallback step, and every action they took (decoded from the recorded bag) is the
    trainer's greedy action (the argmax of the actor's masked logits) for the same episode."""
    from bags.decode import read_bag
    from cav_nodes.checkpoint import load_checkpoint
    from tests.ros_helpers import PATIENT, fresh_domain_id, launch_argv, process_group, ros_env
    from training.replay import collate

    out = tmp_path / "run"
    assert _ppo_run(out) == 0
    checkpoint = out / "checkpoints" / "last"
    domain = fresh_domain_id()
    bag, report = tmp_path / "bag", tmp_path / "drive.json"
    argv = launch_argv(*PATIENT, "--episodes", "1", "--seed", "17", "--policy", str(checkpoint),
                       "--set", "episode_steps=40", "--set", "warmup_steps=100",
                       # SUMO drives the warm-up: the recurrent state the nodes start step 0
                       # with is then the fresh one the trainer's greedy pass starts from.
                       "--set", "warmup_driver=sumo",
                       "--record", str(bag), "--json", str(report),
                       "--run-dir", str(tmp_path / "stack"), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    episode = json.loads(report.read_text())["episodes"][0]
    assert episode["steps"] == 40 and episode["fallback_steps"] == 0

    recorded = read_bag(bag).episodes
    assert len(recorded) == 1
    learner = PPOLearner(PPOConfig())
    learner.agent.load_state_dict(load_checkpoint(checkpoint).agent.state_dict())
    batch = collate(recorded)
    greedy = learner.greedy_actions(batch)[0, :-1].numpy()
    taken = recorded[0].actions
    occupied = taken >= 0
    assert occupied.sum() > 100
    assert np.array_equal(greedy[occupied], taken[occupied])

    # --sample: the nodes draw from the actor's masked softmax, as the in-process team does
    from cav_nodes.policies import TeamPolicy
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv
    from tests.ros_helpers import replay_in_process

    sampled = tmp_path / "sampled.json"
    argv = launch_argv(*PATIENT, "--episodes", "1", "--seed", "17", "--policy", str(checkpoint),
                       "--sample",
                       "--set", "episode_steps=40", "--set", "warmup_steps=100",
                       "--json", str(sampled), "--run-dir", str(tmp_path / "stack-sampled"),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    env = IntersectionEnv(EnvConfig.from_kwargs(episode_steps=40, warmup_steps=100))
    try:
        team = TeamPolicy.build(str(checkpoint), spec=env.spec, sample=True)
        [replayed] = replay_in_process(json.loads(sampled.read_text()), env, team)
    finally:
        env.close()
    assert not np.array_equal(replayed.actions, taken)  # not the greedy episode
