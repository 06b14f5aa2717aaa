"""TD targets on ``Q_tot``: Peng's Q(lambda) (the paper's modified QMIX) and one-step TD.

Inputs are padded batches of episodes, time-major per episode:

- ``rewards`` ``(B, T)``: reward of transition ``t`` (already clipped if the variant clips);
- ``terminated`` ``(B, T)``: 1 at the transition that ended the episode for good (no bootstrap);
  an episode that stopped at the step limit (truncation) has none, and bootstraps;
- ``filled`` ``(B, T)``: 1 for real transitions, 0 for padding;
- ``next_values`` ``(B, T)``: ``max_a Q_tot(s_{t+1}, a)`` from the target networks.

The Q(lambda) recursion, for an episode of ``L`` real transitions::

    G_{L-1} = r_{L-1} + gamma * (1 - term_{L-1}) * V_L
    G_t     = r_t + gamma * ((1 - lambda) * V_{t+1} + lambda * G_{t+1})     (t < L - 1)

(no episode terminates before its last transition). Padded entries come out as 0 and are masked
out of the loss by ``filled``.
"""

from __future__ import annotations

import torch


def q_lambda_targets(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    filled: torch.Tensor,
    next_values: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """Peng's Q(lambda) returns, ``(B, T)``."""
    _check(rewards, terminated, filled, next_values)
    batch, horizon = rewards.shape
    targets = torch.zeros_like(rewards)
    following = torch.zeros(batch, dtype=rewards.dtype, device=rewards.device)  # G_{t+1}
    has_following = torch.zeros(batch, dtype=torch.bool, device=rewards.device)  # t+1 real?
    for t in reversed(range(horizon)):
        real = filled[:, t] > 0
        bootstrap = (1.0 - terminated[:, t]) * next_values[:, t]
        mixed = torch.where(has_following, (1.0 - lam) * next_values[:, t] + lam * following,
                            bootstrap)
        value = rewards[:, t] + gamma * mixed
        targets[:, t] = torch.where(real, value, torch.zeros_like(value))
        following = torch.where(real, value, following)
        has_following = real
    return targets


def one_step_targets(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    filled: torch.Tensor,
    next_values: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``r_t + gamma * (1 - term_t) * V_{t+1}``, ``(B, T)``, zero on padding."""
    _check(rewards, terminated, filled, next_values)
    return filled * (rewards + gamma * (1.0 - terminated) * next_values)


def _check(*tensors: torch.Tensor) -> None:
    shapes = {tuple(t.shape) for t in tensors}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"targets need four (B, T) tensors of one shape, got {shapes}")
