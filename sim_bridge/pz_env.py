"""PettingZoo ``ParallelEnv`` over :class:`~sim_bridge.env.IntersectionEnv` (one implementation).

Agents are ``cav_0`` ... ``cav_7`` (agent ``cav_i`` is slot ``i``); all of them are live for the
whole episode, an empty slot being an agent whose observation is zero and whose only available
action is the no-op. Each observation is a dict, PettingZoo's convention for action masking:
``{"observation": float32[10], "action_mask": int8[7]}``. Rewards are the team reward, given to
every agent. At the step limit every agent is truncated (not terminated) and ``agents`` empties.

The pymarl-style environment is reachable as :attr:`IntersectionParallelEnv.pymarl`.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from msgs_schema.actions import N_ACTIONS
from msgs_schema.observation import OBS_DIM
from sim_bridge.env import IntersectionEnv


def agent_name(slot: int) -> str:
    """PettingZoo name of slot ``slot``."""
    return f"cav_{slot}"


class IntersectionParallelEnv(ParallelEnv):
    """The intersection as a PettingZoo parallel environment."""

    metadata: ClassVar[dict[str, Any]] = {"name": "cav_intersection_v0", "render_modes": []}

    def __init__(self, env: IntersectionEnv) -> None:
        self.pymarl = env
        self.possible_agents = [agent_name(i) for i in range(env.n_agents)]
        self.agents: list[str] = []
        self._next_seed: int | None = None

    @functools.cache  # noqa: B019 - one space object per agent, as the API asks
    def observation_space(self, agent: str) -> spaces.Space:
        return spaces.Dict(
            {
                "observation": spaces.Box(-1.5, 1.5, shape=(OBS_DIM,), dtype=np.float32),
                "action_mask": spaces.Box(0, 1, shape=(N_ACTIONS,), dtype=np.int8),
            }
        )

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(N_ACTIONS)

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        obs, masks = self.pymarl.get_obs(), self.pymarl.get_avail_actions()
        return {
            name: {"observation": obs[i], "action_mask": masks[i]}
            for i, name in enumerate(self.possible_agents)
        }

    def _infos(self) -> dict[str, dict[str, Any]]:
        holders = self.pymarl.holders
        return {
            name: {"vehicle_id": holders[i], "occupied": holders[i] is not None}
            for i, name in enumerate(self.possible_agents)
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, Any]]]:
        """Start an episode; ``seed`` seeds SUMO (default: the pymarl env's next seed)."""
        self.pymarl.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Step with one action per live agent (a missing agent raises ``ValueError``)."""
        missing = [name for name in self.agents if name not in actions]
        unknown = [name for name in actions if name not in self.possible_agents]
        if missing or unknown:
            raise ValueError(f"actions missing for {missing}, unknown agents {unknown}")
        reward, terminated, info = self.pymarl.step(
            [actions[name] for name in self.possible_agents]
        )
        truncated = info["truncated"]
        names = self.agents
        observations = self._observations()
        infos = self._infos()
        for i, name in enumerate(self.possible_agents):
            infos[name]["collided"] = i in info["collided_slots"]
            if "episode" in info:
                infos[name]["episode"] = info["episode"]
        rewards = dict.fromkeys(names, float(reward))
        terminations = dict.fromkeys(names, bool(terminated))
        truncations = dict.fromkeys(names, bool(truncated))
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state, shape ``(n_agents * OBS_DIM,)``."""
        return self.pymarl.get_state()

    def close(self) -> None:
        self.pymarl.close()
