"""The reward for learning without a road side ranks the crash-free rules above the crashing
greedy one (issue 32), where the paper's weights do not."""

from __future__ import annotations

import pytest

from cav_core.rewards import NO_ROAD_SIDE_COLLISION_WEIGHT
from sim_bridge.config import EnvConfig
from stack.run_setup import set_up_run
from training.rollout import run_episodes

SEEDS = 1000  # development stream: episodes 1000-1002


def _mean_reward(policy: str, alpha_collision: float) -> tuple[float, float]:
    overrides = {"road_side": "none", "reward": "team", "alpha_collision": alpha_collision}
    run = set_up_run(policy, 150.0, overrides)
    records = run_episodes(run.team, 3, SEEDS, run.config)
    reward = sum(r["episode_reward"] for r in records) / len(records)
    return reward, sum(r["collisions"] for r in records) / len(records)


@pytest.mark.sumo
def test_crashing_does_not_pay_without_a_road_side() -> None:
    weight = NO_ROAD_SIDE_COLLISION_WEIGHT
    greedy, greedy_collisions = _mean_reward("accelerate", weight)
    fcfs, fcfs_collisions = _mean_reward("v2v-fcfs", weight)
    sumo, sumo_collisions = _mean_reward("sumo", weight)
    assert greedy_collisions > 1.0 and fcfs_collisions == sumo_collisions == 0.0
    assert fcfs > sumo > greedy
    # the paper's weight ranks the crashing rule first
    paper_greedy, _ = _mean_reward("accelerate", EnvConfig().alpha_collision)
    paper_fcfs, _ = _mean_reward("v2v-fcfs", EnvConfig().alpha_collision)
    assert paper_greedy > paper_fcfs
