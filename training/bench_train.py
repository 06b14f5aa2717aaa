"""``cav-bench train``: environment steps/s and learner updates/s here, and the projected wall
time of the full 1.5 M-step budget with the default recipe.

Measured in one process each (1 thread, as in a run): collection with the batched agent network
(epsilon-greedy) on the real scenario, and ``qmix`` updates on batches of 64 episodes of 200
steps. Projection for ``steps`` with one update every ``episodes_per_update`` episodes on
``cores`` cores: the learner's updates are one serial chain and collection runs beside it, so the
run takes at least the updates' time and at least the total work divided by the cores. The last
line reads ``projected_minutes=<float>``.
"""

from __future__ import annotations

import time

import torch

from cav_nodes.agent_net import untrained_network
from cav_nodes.policies import NetworkTeam
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from training.learner import Learner, LearnerConfig
from training.replay import collate
from training.rollout import collect_episode


def main_train(episodes: int = 6, updates: int = 4, steps: int = 1_500_000,
               episodes_per_update: int = 2, cores: int = 2) -> float:
    torch.set_num_threads(1)
    env = IntersectionEnv(EnvConfig())
    try:
        team = NetworkTeam(untrained_network(0), 8, epsilon=0.3)
        collected, start = [], time.perf_counter()
        for k in range(episodes):
            collected.append(collect_episode(env, team, k))
        collect_s = time.perf_counter() - start
    finally:
        env.close()
    env_rate = sum(e.length for e in collected) / collect_s
    learner = Learner(LearnerConfig())
    batch = collate([collected[i % len(collected)] for i in range(64)])
    learner.update(batch)  # warm-up
    start = time.perf_counter()
    for _ in range(updates):
        learner.update(batch)
    update_s = (time.perf_counter() - start) / updates
    n_updates = steps / 200 / episodes_per_update
    learner_min = n_updates * update_s / 60
    collect_min = steps / env_rate / 60
    projected = max(learner_min, (learner_min + collect_min) / cores)
    print(f"collection (batched agent network, 1 process): {env_rate:,.0f} env steps/s")
    print(f"learner (qmix, batch 64 x 200 steps): {1 / update_s:.2f} updates/s "
          f"({update_s:.2f} s each)")
    print(f"budget {steps:,} steps = {n_updates:,.0f} updates: learner {learner_min:.1f} min, "
          f"collection {collect_min:.1f} min of one core, on {cores} cores")
    print(f"projected_minutes={projected:.1f}")
    return projected
