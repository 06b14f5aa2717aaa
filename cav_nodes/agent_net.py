"""The QMIX agent network: the deployable half of QMIX, shared by all agents (parameter sharing).

Input layout, shape ``(batch, input_dim)`` with ``input_dim = obs_dim + n_actions + n_agents``:

====================  ======================================================================
entries               meaning
====================  ======================================================================
``[0, obs_dim)``      the agent's observation (layout: :mod:`msgs_schema.observation`)
next ``n_actions``    one-hot of the agent's previous action (all zero at a vehicle's first step)
next ``n_agents``     one-hot of the agent's slot index (its id)
====================  ======================================================================

Architecture: FC(input, 64) -> ReLU -> GRUCell(64, 64) -> FC(64, n_actions) giving Q-values;
unavailable actions are masked to ``-inf`` before any argmax. The same network is the actor of
the policy-gradient variants (:mod:`training.ppo`), whose outputs are then action logits: greedy
is the same argmax, and :func:`sample_masked` draws from their masked softmax.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from msgs_schema.actions import N_ACTIONS
from msgs_schema.observation import OBS_DIM
from msgs_schema.topics import N_SLOTS


@dataclass(frozen=True)
class AgentNetConfig:
    """Dimensions of the agent network (every one follows from the contract by default)."""

    obs_dim: int = OBS_DIM
    n_actions: int = N_ACTIONS
    n_agents: int = N_SLOTS
    hidden_dim: int = 64

    @property
    def input_dim(self) -> int:
        return self.obs_dim + self.n_actions + self.n_agents

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class AgentNetwork(nn.Module):
    """FC -> ReLU -> GRUCell -> FC, one step at a time (the recurrence is over decision steps)."""

    def __init__(self, config: AgentNetConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else AgentNetConfig()
        c = self.config
        self.fc_in = nn.Linear(c.input_dim, c.hidden_dim)
        self.gru = nn.GRUCell(c.hidden_dim, c.hidden_dim)
        self.fc_out = nn.Linear(c.hidden_dim, c.n_actions)

    def initial_hidden(self, batch: int = 1) -> torch.Tensor:
        """Zero hidden state, shape ``(batch, hidden_dim)``, on the network's device."""
        return torch.zeros(batch, self.config.hidden_dim, device=self.fc_in.weight.device)

    def forward(
        self, inputs: torch.Tensor, hidden: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``inputs`` ``(batch, input_dim)``, ``hidden`` ``(batch, hidden_dim)`` ->
        ``(q_values (batch, n_actions), new_hidden (batch, hidden_dim))``."""
        if inputs.shape[-1] != self.config.input_dim:
            raise ValueError(
                f"agent network expects inputs of size {self.config.input_dim}, got "
                f"{tuple(inputs.shape)}"
            )
        x = torch.relu(self.fc_in(inputs))
        new_hidden = self.gru(x, hidden)
        return self.fc_out(new_hidden), new_hidden


def build_inputs(
    obs: torch.Tensor, last_action: torch.Tensor, agent_id: torch.Tensor, config: AgentNetConfig
) -> torch.Tensor:
    """Concatenate the input layout.

    Args:
        obs: ``(batch, obs_dim)`` float.
        last_action: ``(batch,)`` long, the previous action index or ``-1`` for none.
        agent_id: ``(batch,)`` long, slot indices.
    Returns:
        ``(batch, input_dim)`` float32.
    """
    batch, device = obs.shape[0], obs.device
    action_one_hot = torch.zeros(batch, config.n_actions, device=device)
    has_last = last_action >= 0
    if has_last.any():
        action_one_hot[has_last, last_action[has_last]] = 1.0
    id_one_hot = torch.zeros(batch, config.n_agents, device=device)
    id_one_hot[torch.arange(batch, device=device), agent_id] = 1.0
    return torch.cat([obs.float(), action_one_hot, id_one_hot], dim=-1)


def masked_greedy(q_values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Argmax of ``q_values`` ``(batch, n_actions)`` over available actions (``mask`` 1);
    ties go to the lowest index. Returns ``(batch,)`` long."""
    masked = q_values.masked_fill(mask == 0, float("-inf"))
    return masked.argmax(dim=-1)


def uniform_action(mask: np.ndarray, rng: np.random.Generator) -> int:
    """A uniform draw among the available actions (``mask`` non-zero): epsilon-greedy's random
    pick. The same draw, from the same one number of ``rng``'s stream, as
    ``rng.choice(np.flatnonzero(mask))`` (which draws ``integers(0, n)``), at a fifth of its
    cost."""
    available = np.flatnonzero(mask)
    return int(available[rng.integers(0, available.size)])


def sample_masked(logits: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> int:
    """One draw from the softmax of ``logits`` ``(n_actions,)`` over the available actions
    (``mask`` 1): the policy-gradient actor's stochastic choice. Exactly one uniform number is
    drawn from ``rng`` (inverse CDF in float64), so a slot's random stream advances alike in a
    node and in the trainer's collectors."""
    available = np.flatnonzero(np.asarray(mask) != 0)
    if available.size == 0:
        raise ValueError("sample_masked needs at least one available action")
    chosen = np.asarray(logits, dtype=np.float64)[available]
    weights = np.exp(chosen - chosen.max())
    cumulative = np.cumsum(weights / weights.sum())
    draw = rng.random()
    return int(available[min(int(np.searchsorted(cumulative, draw, side="right")),
                             available.size - 1)])


def untrained_network(seed: int, config: AgentNetConfig | None = None) -> AgentNetwork:
    """A clearly untrained agent network whose weights are PyTorch's default initialisation
    drawn from ``seed``: the same seed gives the same weights in every process."""
    generator_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        return AgentNetwork(config)
    finally:
        torch.random.set_rng_state(generator_state)
