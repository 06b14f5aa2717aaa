"""The packed unroll (training.recurrence) on the edge cases of its layout, against a GRU cell
stepped under autograd in float64: all slots empty, a segment spanning the whole episode, every
row a restart, one step, shared start rows that continue; the joint online/target unroll; and
the learner's other fast paths against their step-by-step definitions (the QMIX mixer's
hand-written backward, the Q(lambda) scan, the time-major inputs)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from cav_nodes.agent_net import AgentNetConfig, AgentNetwork, build_inputs
from training.learner import UnrollInputs
from training.mixers import QMixer
from training.recurrence import Packing, Workspace, unroll_agent, unroll_pair
from training.replay import collate
from training.targets import q_lambda_targets

CONFIG = AgentNetConfig(obs_dim=3, n_actions=4, n_agents=3, hidden_dim=5)
TIGHT = 1e-10
"""float64: the two paths differ by rounding only."""


def network(seed: int) -> AgentNetwork:
    torch.manual_seed(seed)
    net = AgentNetwork(CONFIG).double()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.5)
    return net


def cell_loop(net: AgentNetwork, features: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """The reference: the cell stepped under autograd, ``(T, N, A)``."""
    hidden = torch.zeros(features.shape[1], CONFIG.hidden_dim, dtype=features.dtype)
    outs = []
    for t in range(features.shape[0]):
        if t > 0:
            hidden = hidden * keep[t]
        q, hidden = net(features[t], hidden)
        outs.append(q)
    return torch.stack(outs)


def case(name: str, steps: int = 9, seqs: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """``(features (T, N, D), keep (T, N, 1))`` of one edge case, float64."""
    gen = torch.Generator().manual_seed(len(name))
    features = torch.randn(steps, seqs, CONFIG.input_dim, generator=gen, dtype=torch.float64)
    keep = (torch.rand(steps, seqs, 1, generator=gen) > 0.3).double()
    if name == "all_empty":  # every row an empty slot: zero inputs but the slot id, restarting
        features.zero_()
        features[..., -CONFIG.n_agents :] = torch.eye(CONFIG.n_agents, dtype=torch.float64)[
            torch.arange(seqs) % CONFIG.n_agents]
        keep.zero_()
    elif name == "whole_episode":  # one segment per sequence, from t = 0 to the end
        keep.fill_(1.0)
    elif name == "all_restarts":  # single-step segments only
        keep.zero_()
    elif name == "one_step":
        features, keep = features[:1], keep[:1]
    elif name == "shared_starts":  # identical start rows that go on (step 1 gathers them)
        keep.fill_(1.0)
        keep[4, :2] = 0.0
        features[0] = features[0, :1]  # every sequence starts from the same inputs
        features[4, :2] = features[0, 0]
    elif name == "mixed":
        keep[0] = 1.0  # row 0 is ignored: every sequence starts from zero
        keep[3] = 0.0
    return features, keep


CASES = ["all_empty", "whole_episode", "all_restarts", "one_step", "shared_starts", "mixed"]


@pytest.mark.parametrize("name", CASES)
def test_packed_unroll_equals_the_cell_loop_values_and_gradients(name: str) -> None:
    features, keep = case(name)
    net = network(1)
    weights = torch.randn(features.shape[0], features.shape[1], CONFIG.n_actions,
                          dtype=torch.float64)
    fused = unroll_agent(net, features, keep, Workspace())
    reference = cell_loop(net, features, keep)
    torch.testing.assert_close(fused, reference, rtol=0.0, atol=TIGHT)
    g_fused = torch.autograd.grad((fused * weights).sum(), list(net.parameters()))
    g_reference = torch.autograd.grad((reference * weights).sum(), list(net.parameters()))
    for a, b in zip(g_fused, g_reference, strict=True):
        torch.testing.assert_close(a, b, rtol=0.0, atol=TIGHT)
    with torch.no_grad():  # the forward-only path
        torch.testing.assert_close(unroll_agent(net, features, keep), reference, rtol=0.0,
                                   atol=TIGHT)


@pytest.mark.parametrize("name", CASES)
def test_packing_layout(name: str) -> None:
    features, keep = case(name)
    packing = Packing.of(features, keep)
    steps, seqs = keep.shape[:2]
    sizes = packing.sizes
    assert all(a >= b for a, b in itertools.pairwise(sizes[1:]))  # later steps: fewer rows
    assert packing.rows == sizes[0] + int(keep[1:].sum())  # every continuing row once
    flat = features.reshape(steps * seqs, -1)
    # Each time-major row's outputs sit at a packed row fed with the same inputs.
    assert torch.equal(flat[packing.source[packing.place]], flat)
    restart = keep.reshape(-1) == 0
    restart[:seqs] = True
    assert bool((packing.place[restart] < sizes[0]).all())
    assert bool((packing.place[~restart] >= sizes[0]).all())
    # A continuing row's predecessor is its own sequence's previous row.
    later = (~restart).nonzero().squeeze(1)
    assert torch.equal(packing.prev[packing.place[later] - sizes[0]], packing.place[later - seqs])
    if name == "all_empty":
        assert sizes == (min(seqs, CONFIG.n_agents),)  # one row per slot id
    if name == "whole_episode":
        assert sizes == (seqs,) * steps and sizes[0] == seqs


def test_shared_start_rows_are_computed_once() -> None:
    features, keep = case("shared_starts")
    packing = Packing.of(features, keep)
    assert packing.sizes[0] == 1  # all six starts share the inputs of sequence 0's first row
    assert packing.sizes[1] == features.shape[1] + 2  # and all six segments go on


def test_distinct_rows_never_merge_different_bits() -> None:
    features = torch.zeros(2, 4, CONFIG.input_dim, dtype=torch.float64)
    features[:, 1, 0] = -0.0  # equal to 0.0, different bits: kept apart (no harm, no merge)
    features[:, 2, 0] = float("nan")
    features[:, 3, 0] = float("nan")
    packing = Packing.of(features, torch.zeros(2, 4, 1, dtype=torch.float64))
    assert packing.sizes[0] >= 2
    flat = features.reshape(8, -1)
    rep = flat[packing.source[packing.place]]
    assert torch.equal(rep.view(torch.int64), flat.view(torch.int64))  # bit for bit


def test_bad_keep_and_empty_unrolls_are_refused() -> None:
    features, keep = case("mixed")
    with pytest.raises(ValueError, match="0/1"):
        Packing.of(features, keep * 0.5 + 0.25)
    with pytest.raises(ValueError, match="nothing to unroll"):
        Packing.of(features[:, :0], keep[:, :0])


def test_pair_unroll_gives_the_target_without_gradients() -> None:
    features, keep = case("mixed")
    online, target = network(2), network(3)
    weights = torch.randn(*features.shape[:2], CONFIG.n_actions, dtype=torch.float64)
    qs, target_qs = unroll_pair(online, target, features, keep, Workspace())
    assert target_qs is not None and not target_qs.requires_grad
    torch.testing.assert_close(qs, cell_loop(online, features, keep), rtol=0.0, atol=TIGHT)
    with torch.no_grad():
        torch.testing.assert_close(target_qs, cell_loop(target, features, keep), rtol=0.0,
                                   atol=TIGHT)
    (qs * weights).sum().backward()
    assert all(p.grad is None for p in target.parameters())
    expected = torch.autograd.grad((cell_loop(online, features, keep) * weights).sum(),
                                   list(online.parameters()))
    for p, g in zip(online.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, g, rtol=0.0, atol=TIGHT)


def test_qmix_hand_written_backward_equals_autograd() -> None:
    torch.manual_seed(0)
    mixer = QMixer(state_dim=5, n_agents=3, embed_dim=4, hypernet_dim=6).double()
    with torch.no_grad():
        for p in mixer.parameters():
            p.normal_(0.0, 0.7)
    qs = torch.randn(11, 3, dtype=torch.float64, requires_grad=True)
    states = torch.randn(11, 5, dtype=torch.float64, requires_grad=True)
    states.data[0] = 0.0  # a row where the hypernetworks see their biases only
    fast, slow = mixer(qs, states), mixer.reference(qs, states)
    torch.testing.assert_close(fast, slow, rtol=0.0, atol=TIGHT)
    weights = torch.randn(11, 1, dtype=torch.float64)
    inputs = [qs, states, *mixer.parameters()]
    for a, b in zip(torch.autograd.grad((fast * weights).sum(), inputs),
                    torch.autograd.grad((slow * weights).sum(), inputs), strict=True):
        torch.testing.assert_close(a, b, rtol=0.0, atol=TIGHT)
    with torch.no_grad():
        torch.testing.assert_close(mixer(qs, states), slow, rtol=0.0, atol=TIGHT)


def test_qmix_stale_graph_refuses_its_backward() -> None:
    mixer = QMixer(state_dim=5, n_agents=3, embed_dim=4)
    qs, states = torch.randn(6, 3, requires_grad=True), torch.randn(6, 5)
    first = mixer(qs, states)
    mixer(qs, states + 1.0)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        first.sum().backward()


def q_lambda_by_steps(rewards: torch.Tensor, terminated: torch.Tensor, filled: torch.Tensor,
                      values: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """Peng's Q(lambda) one step at a time, backwards (the definition)."""
    batch, horizon = rewards.shape
    targets = torch.zeros_like(rewards)
    following = torch.zeros(batch, dtype=rewards.dtype)
    has_following = torch.zeros(batch, dtype=torch.bool)
    for t in reversed(range(horizon)):
        real = filled[:, t] > 0
        bootstrap = (1.0 - terminated[:, t]) * values[:, t]
        mixed = torch.where(has_following, (1.0 - lam) * values[:, t] + lam * following,
                            bootstrap)
        value = rewards[:, t] + gamma * mixed
        targets[:, t] = torch.where(real, value, torch.zeros_like(value))
        following = torch.where(real, value, following)
        has_following = real
    return targets


@pytest.mark.parametrize("horizon", [1, 2, 7, 64, 200])
def test_q_lambda_scan_equals_the_recursion(horizon: int) -> None:
    gen = torch.Generator().manual_seed(horizon)
    shape = (6, horizon)
    rewards = torch.randn(shape, generator=gen, dtype=torch.float64) * 4
    terminated = (torch.rand(shape, generator=gen) < 0.1).double()
    filled = (torch.rand(shape, generator=gen) < 0.85).double()  # holes (fallback steps)
    values = torch.randn(shape, generator=gen, dtype=torch.float64) * 30
    values[filled == 0] = float("-inf")  # padding's maxima need not be finite
    for lam in (0.0, 0.4, 1.0):
        scan = q_lambda_targets(rewards, terminated, filled, values, 0.99, lam)
        assert bool(torch.isfinite(scan).all())
        torch.testing.assert_close(scan, q_lambda_by_steps(rewards, terminated, filled, values,
                                                           0.99, lam), rtol=1e-12, atol=1e-9)


def test_time_major_inputs_equal_build_inputs() -> None:
    from tests.test_learner_fused import random_episode

    config = AgentNetConfig(obs_dim=4, n_actions=5, n_agents=3, hidden_dim=8)
    rng = np.random.default_rng(0)
    batch = collate([random_episode(rng, int(rng.integers(3, 12)), config) for _ in range(4)])
    inputs = UnrollInputs.of(batch, config)
    b, steps, n, _ = batch.obs.shape
    ids = torch.arange(n).repeat(steps * b)
    expected = build_inputs(batch.obs.transpose(0, 1).reshape(steps * b * n, -1),
                            batch.last_actions.transpose(0, 1).reshape(-1), ids, config)
    assert torch.equal(inputs.features, expected.view(steps, b * n, -1))
    assert torch.equal(inputs.keep.reshape(-1),
                       (batch.last_actions.transpose(0, 1).reshape(-1) >= 0).float())
