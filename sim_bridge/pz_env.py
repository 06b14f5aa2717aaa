"""PettingZoo ``ParallelEnv`` over :class:`~sim_bridge.env.IntersectionEnv` (one implementation).

Agents are ``cav_0`` ... ``cav_7`` (agent ``cav_i`` is slot ``i``); all of them are live for the
whole episode, an empty slot being an agent whose observation is zero and whose only available
action is the no-op. Each observation is a dict, PettingZoo's convention for action masking:
``{"observation": float32[obs_dim], "action_mask": int8[n_actions]}``, both sizes those of the
environment's spec (``obs_dim`` 10 for ``obs=paper``, 49 for ``obs=v2x``:
:data:`msgs_schema.observation.OBS_LAYOUTS`; 7 actions). :meth:`state` is the global state,
``float32[n_agents * obs_dim]``, described by :attr:`IntersectionParallelEnv.state_space`.
Rewards are the team reward, given to every agent. At the step limit every agent is truncated
(not terminated) and ``agents`` empties.

The pymarl-style environment is reachable as :attr:`IntersectionParallelEnv.pymarl`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sim_bridge.env import IntersectionEnv

OBS_BOUND = 1.5
"""Bound of every observation entry in the spaces: the layouts keep their entries in [-1, 1]
(a speed may pass its limit a little), :mod:`msgs_schema.observation`."""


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
        obs_dim, n_actions = env.spec.obs_dim, env.spec.n_actions  # the spec's layout
        # One space object per agent, built once, as the API asks.
        self.observation_spaces: dict[str, spaces.Space] = {
            name: spaces.Dict({
                "observation": spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(obs_dim,),
                                          dtype=np.float32),
                "action_mask": spaces.Box(0, 1, shape=(n_actions,), dtype=np.int8),
            })
            for name in self.possible_agents
        }
        self.action_spaces: dict[str, spaces.Space] = {
            name: spaces.Discrete(n_actions) for name in self.possible_agents
        }
        self.state_space = spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(env.get_state_size(),),
                                      dtype=np.float32)
        """The space of :meth:`state`: every slot's observation, concatenated."""

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        obs, masks = self.pymarl.get_obs(), self.pymarl.get_avail_actions()
        return {
            name: {"observation": obs[i], "action_mask": masks[i]}
            for i, name in enumerate(self.possible_agents)
        }

    def _infos(self) -> dict[str, dict[str, Any]]:
        """Per agent: its vehicle, whether it has one, and ``warmup`` (the state is part of a
        policy-driven warm-up: the next step is driven but not scored, ``warmup_driver``)."""
        holders = self.pymarl.holders
        warming_up = self.pymarl.warming_up
        return {
            name: {"vehicle_id": holders[i], "occupied": holders[i] is not None,
                   "warmup": warming_up}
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
        """Global state, shape ``(n_agents * obs_dim,)`` (:attr:`state_space`)."""
        return self.pymarl.get_state()

    def close(self) -> None:
        self.pymarl.close()
