"""The rewards of one step, as pure functions (``--set reward=paper|team``).

``paper`` (:func:`team_reward`, the paper's; the default, for reproducing it):

``r = -sum_i alpha1 * [v_i < V_min] + sum_i alpha2 * v_i / v_max - sum_i alpha3 * [collision_i]``

summed over the occupied slots only (an empty slot contributes nothing). It sees the 8 slot
vehicles and nobody else, so a CAV that holds back for a platoon of another lane loses reward
although every vehicle on the road gains: measured here, it ranks the greedy ``accelerate`` rule
above policies that are faster for all vehicles.

``team`` (:func:`road_reward`, for the coordination runs) counts every vehicle on the road after
the step, human-driven ones included, averaged so that its scale is the paper's:

``r = N * mean_j (alpha2 * v_j / v_max - alpha1 * [v_j < V_min]) - alpha3 * C``

with ``j`` over the ``M`` vehicles on the road (the mean is 0 when it is empty), ``N`` the slot
count (8: a road in which every vehicle drives as a slot vehicle would score the paper's reward)
and ``C`` the vehicles that collided in the step, whoever they are. Its speed term is ``N * alpha2
/ v_max`` times the per-step mean speed of all vehicles, so an episode's sum of it ranks episodes
exactly as the reported average speed does (:mod:`sim_bridge.metrics`); the low-speed term counts
the share of vehicles standing, a step's share of delay.

In both, speeds enter normalised by the speed limit, ``V_min`` is compared in m/s (the same test
as ``v / v_max < V_min / v_max``), and clipping to the paper's ``[-5, 10]`` is left to the trainer
so that the environment reports the true value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

REWARDS = ("paper", "team")
"""The reward choices (``EnvConfig.reward``): the paper's slot reward and the road's team one."""

NO_ROAD_SIDE_COLLISION_WEIGHT = 200.0
"""``alpha_collision`` of the ``team`` reward for learning without a road side (issue 32): a
collision then costs what about 1.9 m/s of every vehicle's average speed over a 200-step
episode earns, so crashing does not pay. Measured on development seeds (30 cold episodes, no
road side), the episode sums at 150 / 300 veh/h/lane: ``accelerate`` (2.2 / 3.2 collisions an
episode) 386 / -56, ``v2v-fcfs`` (no road side, 0 / 0.03) 1,128 / 1,050, SUMO's drivers (no
collision, 7.4 m/s) 598 / 587: every crash-free rule ranks above the crashing greedy one. At the
paper's weight 5 ``accelerate`` ranks first (1,244 / 1,205 against 1,128 / 1,063), and weights
up to 150 still rank it above SUMO's drivers at 150. ``tests/test_reward_ranking.py`` checks
the ranking."""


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


def road_reward(
    speeds_mps: Sequence[float], n_collided: int, n_slots: int, weights: RewardWeights
) -> float:
    """The ``team`` reward of one step (module docstring): ``speeds_mps`` of every vehicle on the
    road after the step, ``n_collided`` vehicles that collided in it, ``n_slots`` the slot count."""
    if n_collided < 0 or n_slots < 1:
        raise ValueError(f"n_collided={n_collided} must be >= 0 and n_slots={n_slots} >= 1")
    per_vehicle = 0.0
    for speed in speeds_mps:
        per_vehicle += weights.alpha_speed * speed / weights.v_max_mps
        if speed < weights.v_min_mps:
            per_vehicle -= weights.alpha_low_speed
    mean = per_vehicle / len(speeds_mps) if len(speeds_mps) else 0.0
    return n_slots * mean - weights.alpha_collision * n_collided
