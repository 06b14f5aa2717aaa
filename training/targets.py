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
    """Peng's Q(lambda) returns, ``(B, T)``.

    The recursion is linear, ``G_t = c_t + a_t G_{t+1}`` with ``a_t = gamma * lambda`` where
    transition ``t + 1`` is real (0 where it is not: ``G_t`` then bootstraps) and ``c_t`` the
    rest of the step's target, so it is solved by a doubling scan (``ceil(log2 T)`` rounds of
    a few whole-batch ops) instead of ``T`` steps of small ops: after the round of offset
    ``s``, ``G_t`` holds the sum over ``t <= k < t + 2s`` and ``A_t`` the product of the
    ``a`` over ``[t, t + 2s)``. Same values up to float rounding (the sums' order differs)."""
    _check(rewards, terminated, filled, next_values)
    horizon = rewards.shape[1]
    real = filled > 0  # (B, T)
    following = torch.zeros_like(real)  # transition t + 1 is real: G_t goes on into G_{t+1}
    following[:, :-1] = real[:, 1:]
    mixed = torch.where(following, (1.0 - lam) * next_values,
                        (1.0 - terminated) * next_values)
    # Padding's c is 0 so that no value of a padded step (maybe not finite) reaches a real one.
    g = torch.where(real, rewards + gamma * mixed, torch.zeros_like(rewards))  # c_t, then G_t
    a = following.to(rewards.dtype) * (gamma * lam)  # a_t, then A_t
    shift = 1
    while shift < horizon:
        reach = horizon - shift  # t with a partner t + shift inside the horizon
        term = a[:, :reach] * g[:, shift:]  # where a is 0, G_{t+s} must not count at all
        g = torch.cat([g[:, :reach] + torch.where(a[:, :reach] != 0, term, 0.0),
                       g[:, reach:]], dim=1)
        a = torch.cat([a[:, :reach] * a[:, shift:], torch.zeros_like(a[:, reach:])], dim=1)
        shift *= 2
    return torch.where(real, g, torch.zeros_like(g))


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
