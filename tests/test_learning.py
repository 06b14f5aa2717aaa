"""QMIX pieces without SUMO or ROS: Q(lambda) targets, mixer monotonicity and IGM, and a
cooperative game that value decomposition with a state-conditioned mixer solves and independent
learners do not."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from cav_nodes.agent_net import AgentNetConfig
from msgs_schema.episode import Episode
from training.learner import Learner
from training.mixers import QMixer, VDNMixer
from training.registry import method
from training.replay import collate, last_actions_of
from training.targets import one_step_targets, q_lambda_targets

GAMMA, LAM = 0.9, 0.5


def test_q_lambda_by_hand_with_truncation_termination_and_padding() -> None:
    # Episode 0: 3 transitions, truncated (bootstraps from V_3). Episode 1: 2, terminated, padded.
    rewards = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 0.0]])
    terminated = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    filled = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    values = torch.tensor([[10.0, 20.0, 30.0], [40.0, 50.0, 99.0]])  # V_{t+1}
    g = q_lambda_targets(rewards, terminated, filled, values, GAMMA, LAM)
    g02 = 3.0 + GAMMA * 30.0
    g01 = 2.0 + GAMMA * ((1 - LAM) * 20.0 + LAM * g02)
    g00 = 1.0 + GAMMA * ((1 - LAM) * 10.0 + LAM * g01)
    g11 = 5.0  # terminated: no bootstrap
    g10 = 4.0 + GAMMA * ((1 - LAM) * 40.0 + LAM * g11)
    expected = torch.tensor([[g00, g01, g02], [g10, g11, 0.0]])
    assert torch.allclose(g, expected)
    # lambda = 0 is one-step TD; lambda = 1 is the Monte-Carlo return with a final bootstrap.
    assert torch.allclose(
        q_lambda_targets(rewards, terminated, filled, values, GAMMA, 0.0),
        one_step_targets(rewards, terminated, filled, values, GAMMA),
    )
    mc = q_lambda_targets(rewards, terminated, filled, values, GAMMA, 1.0)
    assert mc[0, 0] == pytest.approx(1 + GAMMA * 2 + GAMMA**2 * 3 + GAMMA**3 * 30)
    with pytest.raises(ValueError):
        q_lambda_targets(rewards, terminated, filled, values[:, :2], GAMMA, LAM)


def test_qmix_is_monotonic_in_every_agent_q() -> None:
    torch.manual_seed(0)
    mixer = QMixer(state_dim=80, n_agents=8)
    qs = torch.randn(256, 8, requires_grad=True)
    states = torch.randn(256, 80)
    mixer(qs, states).sum().backward()
    assert (qs.grad >= 0).all()


def test_igm_per_agent_argmaxes_maximise_q_tot() -> None:
    torch.manual_seed(1)
    n_agents, n_actions = 3, 4
    mixer = QMixer(state_dim=5, n_agents=n_agents, embed_dim=8)
    for _ in range(20):
        agent_q = torch.randn(n_agents, n_actions)
        state = torch.randn(1, 5)
        joint = list(itertools.product(range(n_actions), repeat=n_agents))
        chosen = torch.stack([agent_q[torch.arange(n_agents), torch.tensor(a)] for a in joint])
        q_tot = mixer(chosen, state.expand(len(joint), 5)).squeeze(-1)
        best = joint[int(q_tot.argmax())]
        greedy = tuple(agent_q.argmax(dim=1).tolist())
        assert q_tot[joint.index(greedy)] >= q_tot.max() - 1e-6, (best, greedy)
    assert VDNMixer()(torch.ones(2, 3), torch.zeros(2, 1)).tolist() == [[3.0], [3.0]]


S1, S2A, S2B = np.eye(3, dtype=np.float32)
PAY_2B = np.array([[0.0, 1.0], [1.0, 8.0]])


def two_step_episode(rng: np.random.Generator, first: tuple[int, int] | None = None) -> Episode:
    """Rashid et al.'s two-step game: agent 0's first action picks state 2A (every joint action
    pays 7) or 2B (pays 8 only if both take action 1)."""
    a0 = np.array(first) if first is not None else rng.integers(0, 2, size=2)
    a1 = rng.integers(0, 2, size=2)
    second = S2A if a0[0] == 0 else S2B
    reward = 7.0 if a0[0] == 0 else PAY_2B[a1[0], a1[1]]
    obs = np.stack([np.stack([s, s]) for s in (S1, second, second)])
    return Episode(
        seed=0, obs=obs, avail=np.ones((3, 2, 2), np.int8),
        actions=np.stack([a0, a1]).astype(np.int64), fallback=np.zeros((2, 2), bool),
        reward=np.array([0.0, reward]), collisions=np.zeros(2, np.int64),
        vehicles=np.array([["x", "y"]] * 3, dtype=object), terminated=True, truncated=False,
    )


def train_two_step(variant: str) -> Learner:
    cfg = method(variant).config(
        lr=3e-3, reward_clip=None, target_update_period=20, td_lambda=0.0
    )
    learner = Learner(cfg, AgentNetConfig(obs_dim=3, n_actions=2, n_agents=2), seed=0)
    rng = np.random.default_rng(0)
    for _ in range(600):
        learner.update(collate([two_step_episode(rng) for _ in range(32)]))
    return learner


def test_qmix_solves_the_two_step_game_that_independent_learners_fail() -> None:
    """From uniformly random play, QMIX's greedy agents go to 2B and coordinate on (1, 1) for 8;
    independent learners, each valuing 2B by its own average over the partner's random actions,
    settle for 2A's 7. (One-step targets: Peng's Q(lambda) would lean on the random behaviour.)"""
    rng = np.random.default_rng(9)
    qmix = train_two_step("qmix")
    qs = qmix.agent_qs(qmix.agent, collate([two_step_episode(rng, first=(1, 1))]))[0]
    assert qs[0, 0].argmax().item() == 1  # agent 0 picks the branch to 2B
    assert qs[1].argmax(dim=-1).tolist() == [1, 1]  # and both coordinate there
    iql = train_two_step("iql")
    assert iql.agent_qs(iql.agent, collate([two_step_episode(rng)]))[0, 0, 0].argmax().item() == 0


def test_last_actions_reset_when_the_vehicle_changes() -> None:
    ep = two_step_episode(np.random.default_rng(0), first=(1, 0))
    ep.vehicles[2, 1] = "z"  # slot 1 gets a new vehicle at the last state
    last = last_actions_of(ep)
    assert last[0].tolist() == [-1, -1]
    assert last[1].tolist() == ep.actions[0].tolist()
    assert last[2, 0] == ep.actions[1, 0] and last[2, 1] == -1


def test_last_actions_equal_a_step_by_step_reading() -> None:
    """The vectorised previous actions equal the rule read one step at a time: the action of the
    step before if the same vehicle (or the same empty slot) holds the slot and that action was
    its own (>= 0), else -1."""
    from msgs_schema.episode import Episode

    rng = np.random.default_rng(4)
    steps, n = 30, 8
    ids = np.array([None, "a", "b", "c"], dtype=object)
    vehicles = ids[rng.integers(0, 4, (steps + 1, n))]
    actions = rng.integers(-1, 7, (steps, n))
    ep = Episode(seed=0, obs=np.zeros((steps + 1, n, 10), np.float32),
                 avail=np.ones((steps + 1, n, 7), np.int8), actions=actions,
                 fallback=np.zeros((steps, n), bool), reward=np.zeros(steps),
                 collisions=np.zeros(steps, np.int64), vehicles=vehicles,
                 terminated=False, truncated=True)
    expected = np.full((steps + 1, n), -1)
    for t in range(1, steps + 1):
        for slot in range(n):
            if vehicles[t, slot] == vehicles[t - 1, slot] and actions[t - 1, slot] >= 0:
                expected[t, slot] = actions[t - 1, slot]
    assert (expected[1:] >= 0).any() and (expected[1:] == -1).any()
    assert np.array_equal(last_actions_of(ep), expected)
