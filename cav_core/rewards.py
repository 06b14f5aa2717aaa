"""The paper's team reward, per step, as a pure function.

``r = -sum_i alpha1 * [v_i < V_min] + sum_i alpha2 * v_i / v_max - sum_i alpha3 * [collision_i]``

summed over the occupied slots only (an empty slot contributes nothing). Speeds enter normalised
by the speed limit, ``V_min`` is compared in m/s (the same test as ``v_i / v_max < V_min / v_max``),
and clipping to the paper's ``[-5, 10]`` is left to the trainer so that the environment reports the
true value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class RewardWeights:
    """Weights and thresholds of the reward (defaults: the paper's table)."""

    alpha_low_speed: float = 0.5
    alpha_speed: float = 1.0
    alpha_collision: float = 5.0
    v_min_mps: float = 2.0
    v_max_mps: float = 15.0


def team_reward(
    speeds_mps: Sequence[float],
    collided: Sequence[bool],
    occupied: Sequence[bool],
    weights: RewardWeights,
) -> float:
    """Team reward of one step; the three sequences are indexed by slot."""
    if not len(speeds_mps) == len(collided) == len(occupied):
        raise ValueError("speeds, collided and occupied must have one entry per slot")
    reward = 0.0
    for speed, crash, present in zip(speeds_mps, collided, occupied, strict=True):
        if not present:
            continue
        if speed < weights.v_min_mps:
            reward -= weights.alpha_low_speed
        reward += weights.alpha_speed * speed / weights.v_max_mps
        if crash:
            reward -= weights.alpha_collision
    return reward
