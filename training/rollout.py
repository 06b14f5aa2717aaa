"""In-process rollouts: run the environment with a team policy and record an :class:`Episode`."""

from __future__ import annotations

import numpy as np

from cav_nodes.policies import NetworkTeam, TeamPolicy
from msgs_schema.episode import Episode
from sim_bridge.env import IntersectionEnv


def collect_episode(env: IntersectionEnv, policy: TeamPolicy | NetworkTeam, seed: int) -> Episode:
    """One episode of ``policy`` on ``env`` seeded with ``seed``, as the episode schema."""
    env.reset(seed=seed)
    policy.reset(seed)
    obs, avail, vehicles = [np.stack(env.get_obs())], [np.stack(env.get_avail_actions())], []
    vehicles.append(list(env.holders))
    actions, fallback, rewards, collisions = [], [], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        holders = list(env.holders)
        chosen = policy.act(env.get_obs(), env.get_avail_actions(), holders)
        reward, terminated, info = env.step(chosen)
        truncated = info["truncated"]
        actions.append([a if v is not None else -1 for a, v in zip(chosen, holders, strict=True)])
        fallback.append([False] * env.n_agents)
        rewards.append(reward)
        collisions.append(info["collisions"])
        obs.append(np.stack(env.get_obs()))
        avail.append(np.stack(env.get_avail_actions()))
        vehicles.append(list(env.holders))
    return Episode(
        seed=seed,
        obs=np.stack(obs).astype(np.float32),
        avail=np.stack(avail).astype(np.int8),
        actions=np.asarray(actions, dtype=np.int64),
        fallback=np.asarray(fallback, dtype=bool),
        reward=np.asarray(rewards, dtype=np.float64),
        collisions=np.asarray(collisions, dtype=np.int64),
        vehicles=np.asarray(vehicles, dtype=object),
        terminated=bool(terminated),
        truncated=bool(truncated),
    )
