"""Environment throughput against raw libsumo on the same scenario files, in the same run.

Both sides step the same episodes (same seeds, same ``.sumocfg``): the baseline calls
``libsumo.simulationStep`` and nothing else; the environment runs its full step (validation,
commands for the 8 slots, slot tracking, leader gaps, collisions, observations, masks, reward,
metrics) with the ``keep`` policy's actions. Only the stepping loops are timed (resets are not),
and the sides alternate per episode so that machine noise hits them alike. The third side is the
*subscription ceiling*: the environment's own libsumo adapter stepped bare (every vehicle's
subscription read, no slot vehicle, no logic), the fastest any environment that reads what this
one reads could be; ``ceiling_ratio`` is the environment's rate over it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import libsumo

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_nodes.policies import TeamPolicy
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv


@dataclass(frozen=True)
class EnvBenchResult:
    env_steps_per_s: float
    raw_steps_per_s: float
    steps: int
    read_only_steps_per_s: float
    """libsumo stepping plus fetching the environment's subscriptions with no slot vehicle (so no
    leader, position or angle subscriptions), nothing else: the ceiling of any environment that
    reads every vehicle's road, speed, odometer and fuel rate from SUMO every step."""

    @property
    def ratio(self) -> float:
        return self.env_steps_per_s / self.raw_steps_per_s

    @property
    def ceiling_ratio(self) -> float:
        """The environment's rate over the subscription ceiling's (the bar is 0.5)."""
        return self.env_steps_per_s / self.read_only_steps_per_s


def raw_episode_s(env: IntersectionEnv, seed: int) -> float:
    """Seconds of ``env.episode_limit`` bare ``libsumo.simulationStep`` calls on ``env``'s
    scenario files with SUMO's seed ``seed`` (SUMO drives every vehicle, nothing is read): the
    raw baseline. The process's one simulation is reloaded, so ``env`` must be reset before it
    steps again."""
    libsumo.load(["-c", str(env.files.sumocfg), "--seed", str(seed)])
    start = time.perf_counter()
    for _ in range(env.episode_limit):
        libsumo.simulationStep()
    return time.perf_counter() - start


def run_env_bench(episodes: int = 20, seed: int = 0, density: float = DEFAULT_DENSITY_VEH_H_LANE
                  ) -> EnvBenchResult:
    """Time ``episodes`` episodes through the environment and through raw libsumo."""
    env = IntersectionEnv(EnvConfig.from_kwargs(density=density))
    keep = TeamPolicy.build("keep")
    env_time = raw_time = read_time = 0.0
    steps = env.episode_limit
    try:
        for episode in range(episodes):
            env.reset(seed=seed + episode)
            start = time.perf_counter()
            for _ in range(steps):
                env.step(keep.act(env.get_obs(), env.get_avail_actions(), env.holders))
            env_time += time.perf_counter() - start

            raw_time += raw_episode_s(env, seed + episode)

            # The environment's own adapter, stepped bare: subscriptions, no commands, no logic.
            env.sumo.start(seed + episode)
            start = time.perf_counter()
            for _ in range(steps):
                env.sumo.step()
            read_time += time.perf_counter() - start
    finally:
        env.close()
    total = episodes * steps
    return EnvBenchResult(total / env_time, total / raw_time, total, total / read_time)


def main_env(episodes: int = 20, seed: int = 0,
             densities: Sequence[float] = (DEFAULT_DENSITY_VEH_H_LANE,)) -> float:
    """Print the figures of each density, measured one after the other in this run; the last
    line is ``ratio=<float>``, the environment over raw libsumo at the first density."""
    results = [(density, run_env_bench(episodes, seed, density)) for density in densities]
    for density, result in results:
        print(f"scenario: density={density:g} veh/h/lane, {episodes} episodes x 200 steps, "
              "8 agents")
        print(f"raw libsumo: {result.raw_steps_per_s:,.0f} steps/s")
        print(
            "libsumo + reading the vehicles' subscription only (the ceiling): "
            f"{result.read_only_steps_per_s:,.0f} steps/s "
            f"({result.read_only_steps_per_s / result.raw_steps_per_s:.3f} of raw)"
        )
        print(f"environment: {result.env_steps_per_s:,.0f} steps/s, "
              f"{result.ratio:.3f} of raw, ceiling_ratio={result.ceiling_ratio:.3f} at "
              f"{density:g}")
    print(f"ratio={results[0][1].ratio:.3f}")
    return results[0][1].ratio
