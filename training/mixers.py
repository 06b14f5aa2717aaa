"""Value-decomposition mixers: QMIX (monotonic hypernetwork mixer) and VDN (sum).

Shapes: ``agent_qs`` ``(batch, n_agents)`` (the chosen actions' Q-values), ``states``
``(batch, state_dim)``; both return ``q_tot`` ``(batch, 1)``.

QMIX layout (the paper's table, read with the 80-dimensional state as the hypernetworks' input):
``W1 = |Linear(64 -> n*32)(ReLU(Linear(state -> 64)))|``, ``b1 = Linear(state -> 32)``,
``W2 = |Linear(64 -> 32)(ReLU(Linear(state -> 64)))|``, and the final bias from the two-layer
hypernetwork ``b2 = Linear(32 -> 1)(ReLU(Linear(state -> 32)))``;
``q_tot = W2 . ELU(W1 . q + b1) + b2``. The absolute values keep ``dQ_tot/dQ_i >= 0``
(monotonicity), hence the per-agent argmaxes maximise ``Q_tot`` (IGM).
"""

from __future__ import annotations

import torch
from torch import nn


class QMixer(nn.Module):
    def __init__(
        self, state_dim: int, n_agents: int, embed_dim: int = 32, hypernet_dim: int = 64
    ) -> None:
        super().__init__()
        self.state_dim, self.n_agents, self.embed_dim = state_dim, n_agents, embed_dim
        self.hyper_w1 = nn.Sequential(
            nn.Linear(state_dim, hypernet_dim),
            nn.ReLU(),
            nn.Linear(hypernet_dim, n_agents * embed_dim),
        )
        self.hyper_b1 = nn.Linear(state_dim, embed_dim)
        self.hyper_w2 = nn.Sequential(
            nn.Linear(state_dim, hypernet_dim), nn.ReLU(), nn.Linear(hypernet_dim, embed_dim)
        )
        self.hyper_b2 = nn.Sequential(
            nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1)
        )

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        if agent_qs.shape[-1] != self.n_agents or states.shape[-1] != self.state_dim:
            raise ValueError(
                f"QMixer expects agent_qs (..., {self.n_agents}) and states (..., "
                f"{self.state_dim}); got {tuple(agent_qs.shape)} and {tuple(states.shape)}"
            )
        batch = agent_qs.shape[0]
        w1 = torch.abs(self.hyper_w1(states)).view(batch, self.n_agents, self.embed_dim)
        b1 = self.hyper_b1(states).view(batch, 1, self.embed_dim)
        hidden = nn.functional.elu(torch.bmm(agent_qs.view(batch, 1, self.n_agents), w1) + b1)
        w2 = torch.abs(self.hyper_w2(states)).view(batch, self.embed_dim, 1)
        b2 = self.hyper_b2(states).view(batch, 1, 1)
        return (torch.bmm(hidden, w2) + b2).view(batch, 1)


class VDNMixer(nn.Module):
    """``q_tot = sum_i q_i`` (no parameters; the state is ignored)."""

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        del states
        return agent_qs.sum(dim=-1, keepdim=True)
