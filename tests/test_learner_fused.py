"""The learner's fused unroll (training.recurrence) against the reference GRU-cell loop: same
Q-values, loss and gradients on padded batches with vehicle changes and empty slots, the same
parameters after a few updates, and a hand-written backward that matches autograd (gradcheck)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import training.recurrence as recurrence
from cav_nodes.agent_net import AgentNetConfig, AgentNetwork
from msgs_schema.episode import Episode
from training.learner import Learner, LearnerConfig, UnrollInputs, time_updates
from training.recurrence import Workspace, unroll_agent
from training.registry import VALUE_METHODS, method
from training.replay import Batch, collate

SMALL = AgentNetConfig(obs_dim=4, n_actions=5, n_agents=3, hidden_dim=16)
ATOL = 1e-5
GRAD_RTOL = 1e-5
"""Gradients are sums over every step and sequence (thousands of float32 terms) taken in a
different order by the two paths: entries of magnitude ~10 differ by a few 1e-6, so the absolute
1e-5 is widened by 1e-5 of the entry (about 100 float32 ulps)."""


LOSS_RTOL = 1e-6
"""The loss is a sum of thousands of float32 squared errors (magnitude ~100s) whose order differs
between the two paths: a few ulps of the total (6e-8 of 242 seen), so 1e-6 of it on top of the
absolute 1e-5."""


def assert_grads_close(fused: list[torch.Tensor], reference: list[torch.Tensor]) -> None:
    for g_f, g_r in zip(fused, reference, strict=True):
        torch.testing.assert_close(g_f, g_r, rtol=GRAD_RTOL, atol=ATOL)


def random_episode(rng: np.random.Generator, length: int, config: AgentNetConfig) -> Episode:
    """An episode with vehicles leaving and arriving at random steps, empty slots (vehicle
    ``None``, action -1), fallback steps and random masks."""
    n, a = config.n_agents, config.n_actions
    vehicles = np.empty((length + 1, n), dtype=object)
    serial = 0
    for slot in range(n):
        current: str | None = f"v{serial}"
        for t in range(length + 1):
            if t == 0 or rng.random() < 0.1:  # a change: a new vehicle, or the slot empties
                serial += 1
                current = None if rng.random() < 0.25 else f"v{serial}"
            vehicles[t, slot] = current
    actions = rng.integers(0, a, size=(length, n)).astype(np.int64)
    empty = np.array([[v is None for v in row] for row in vehicles[:-1]], dtype=bool)
    fallback = (rng.random((length, n)) < 0.05) & ~empty
    actions[empty | fallback] = -1
    avail = (rng.random((length + 1, n, a)) < 0.7).astype(np.int8)
    avail[..., 0] = 1
    return Episode(
        seed=0, obs=rng.standard_normal((length + 1, n, config.obs_dim)).astype(np.float32),
        avail=avail, actions=actions, fallback=fallback,
        reward=rng.normal(0.0, 4.0, size=length), collisions=np.zeros(length, np.int64),
        vehicles=vehicles, terminated=bool(rng.random() < 0.5), truncated=False,
    )


def random_batch(seed: int, config: AgentNetConfig = SMALL, episodes: int = 5,
                 lengths: tuple[int, int] = (3, 30)) -> Batch:
    rng = np.random.default_rng(seed)
    eps = [random_episode(rng, int(rng.integers(*lengths)), config) for _ in range(episodes)]
    batch = collate(eps)
    assert (batch.filled == 0).any()  # real padding
    assert (batch.last_actions[:, 1:] == -1).any()  # resets after the first step
    return batch


def perturb(learner: Learner, seed: int) -> None:
    """Targets different from the online networks (as between two target copies)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in learner.target_agent.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=generator))


def loss_and_grads(learner: Learner, batch: Batch) -> tuple[torch.Tensor, list[torch.Tensor]]:
    learner.optimizer.zero_grad()
    loss, _ = learner.loss(batch)
    loss.backward()
    grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p)
             for p in learner.params]
    learner.optimizer.zero_grad()
    return loss.detach(), grads


@pytest.fixture(params=[recurrence.CHUNK_ROWS, 7, 40])
def chunk_rows(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> int:
    """The default chunking, one step per chunk, and chunks of a few steps with a short last
    one."""
    monkeypatch.setattr(recurrence, "CHUNK_ROWS", request.param)
    return int(request.param)


@pytest.mark.parametrize("variant", VALUE_METHODS)
def test_fused_q_values_loss_and_gradients_equal_the_cell_loop(variant: str,
                                                                chunk_rows: int) -> None:
    batch = random_batch(1)
    learner = Learner(method(variant).config(), SMALL, seed=3)
    perturb(learner, 4)
    fused = learner.agent_qs(learner.agent, batch)
    reference = learner.agent_qs_cell_loop(learner.agent, batch)
    assert fused.shape == reference.shape == (*batch.obs.shape[:3], SMALL.n_actions)
    torch.testing.assert_close(fused, reference, rtol=0.0, atol=ATOL)
    with torch.no_grad():  # the forward-only path (targets) gives the same values
        torch.testing.assert_close(learner.agent_qs(learner.agent, batch), reference,
                                   rtol=0.0, atol=ATOL)
    loss_f, grads_f = loss_and_grads(learner, batch)
    learner.fused = False
    loss_r, grads_r = loss_and_grads(learner, batch)
    torch.testing.assert_close(loss_f, loss_r, rtol=LOSS_RTOL, atol=ATOL)
    assert any(float(g.abs().max()) > 1e-3 for g in grads_r)  # a real gradient to compare
    assert_grads_close(grads_f, grads_r)


def test_default_dimensions_and_vehicle_resets_mid_chunk() -> None:
    """The trainer's dimensions (8 slots, obs 10, 7 actions, hidden 64) with several chunks."""
    batch = random_batch(2, AgentNetConfig(), episodes=3, lengths=(20, 90))
    learner = Learner(LearnerConfig(), seed=5)
    torch.testing.assert_close(learner.agent_qs(learner.agent, batch),
                               learner.agent_qs_cell_loop(learner.agent, batch),
                               rtol=0.0, atol=ATOL)
    loss_f, grads_f = loss_and_grads(learner, batch)
    learner.fused = False
    loss_r, grads_r = loss_and_grads(learner, batch)
    torch.testing.assert_close(loss_f, loss_r, rtol=LOSS_RTOL, atol=ATOL)
    assert_grads_close(grads_f, grads_r)


@pytest.mark.parametrize("variant", VALUE_METHODS)
def test_updates_keep_fused_and_reference_learners_together(variant: str) -> None:
    # A short target period so that a copy of the targets happens inside the run too.
    config = method(variant).config(target_update_period=2, lr_decay_period=2)
    fused = Learner(config, SMALL, seed=7, fused=True)
    reference = Learner(config, SMALL, seed=7, fused=False)
    for k in range(4):
        batch = random_batch(10 + k)
        out_f, out_r = fused.update(batch), reference.update(batch)
        assert out_f["loss"] == pytest.approx(out_r["loss"], rel=1e-5, abs=ATOL)
        assert out_f["grad_norm"] == pytest.approx(out_r["grad_norm"], rel=1e-5, abs=ATOL)
    # Adam and RMSProp divide by the root of the squared gradients, which can turn a 1e-7
    # difference of a near-zero gradient into a different step; after four steps of at most
    # about lr each, parameters that agree to well under one step (1e-5 < 1e-4) went the
    # same way.
    for p_f, p_r in zip(fused.params, reference.params, strict=True):
        torch.testing.assert_close(p_f, p_r, rtol=0.0, atol=ATOL)


def test_hand_written_backward_matches_autograd_in_float64() -> None:
    torch.manual_seed(0)
    config = AgentNetConfig(obs_dim=2, n_actions=3, n_agents=2, hidden_dim=3)
    network = AgentNetwork(config).double()
    steps, rows = 5, 3
    features = torch.randn(steps, rows, config.input_dim, dtype=torch.float64)
    keep = (torch.rand(steps, rows, 1) > 0.3).double()
    keep[2, 0] = 0.0  # at least one reset after the first step
    params = tuple(p.detach().clone().requires_grad_(True) for p in network.parameters())

    def unroll(*ps: torch.Tensor) -> torch.Tensor:
        out = recurrence._AgentUnroll.apply(features, keep, Workspace(), *ps)
        assert isinstance(out, torch.Tensor)
        return out

    names = [name for name, _ in network.named_parameters()]
    order = [names.index(n) for n in ("fc_in.weight", "fc_in.bias", "gru.weight_ih",
                                      "gru.bias_ih", "gru.weight_hh", "gru.bias_hh",
                                      "fc_out.weight", "fc_out.bias")]
    assert torch.autograd.gradcheck(unroll, tuple(params[i] for i in order))


def test_a_stale_graph_refuses_its_backward_instead_of_using_overwritten_buffers() -> None:
    batch = random_batch(3)
    learner = Learner(LearnerConfig(), SMALL, seed=0)
    inputs = UnrollInputs.of(batch, SMALL)
    first = unroll_agent(learner.agent, inputs.features, inputs.keep, learner._workspace)
    unroll_agent(learner.agent, inputs.features, inputs.keep, learner._workspace)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        first.sum().backward()


def test_time_updates_reports_both_paths() -> None:
    batch = random_batch(4, AgentNetConfig(), episodes=2, lengths=(4, 8))
    threads = torch.get_num_threads()
    report = time_updates(batch, updates=1)
    assert torch.get_num_threads() == threads
    assert set(report) == {"fused_updates_per_s", "reference_updates_per_s", "speedup",
                           "fused_s", "reference_s"}
    assert all(v > 0 for v in report.values())
    with pytest.raises(ValueError):
        time_updates(batch, updates=0)
