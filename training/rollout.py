"""In-process rollouts: a team policy on the environment, recorded as an :class:`Episode` (what
the trainer learns from) or as per-episode metric records (what evaluations report).

Episode ``k`` of :func:`run_episodes` uses seed ``S + k``, so two policies run from the same seed
see the same traffic (the same SUMO random streams) and their figures compare episode by
episode.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np

from cav_nodes.policies import NetworkTeam, TeamPolicy
from msgs_schema.episode import Episode
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv


def start_episode(env: IntersectionEnv, policy: TeamPolicy | NetworkTeam, seed: int,
                  teacher: TeamPolicy | None = None) -> None:
    """Reset ``env`` and ``policy`` on ``seed`` and drive the warm-up (``warmup_driver=policy``):
    the policy acts, its recurrent state carries on into the episode, and none of the warm-up's
    steps is returned, scored or stored. On return the state is the episode's step 0. A
    ``teacher`` is reset too and shown every warm-up state (its advice is dropped)."""
    env.reset(seed=seed)
    policy.reset(seed)
    if teacher is not None:
        teacher.reset(seed)
    while env.warming_up:
        seen, allowed, holders = env.get_obs(), env.get_avail_actions(), env.holders
        if teacher is not None:
            teacher.act(seen, allowed, holders)
        env.step(policy.act(seen, allowed, holders))


def collect_episode(env: IntersectionEnv, policy: TeamPolicy | NetworkTeam, seed: int) -> Episode:
    """One episode of ``policy`` on ``env`` seeded with ``seed``, as the episode schema (from
    step 0: the warm-up is not part of it)."""
    episode, _ = collect_labelled_episode(env, policy, None, seed)
    return episode


def collect_labelled_episode(
    env: IntersectionEnv, policy: TeamPolicy | NetworkTeam, teacher: TeamPolicy | None, seed: int,
) -> tuple[Episode, np.ndarray | None]:
    """One episode that ``policy`` drives, and what ``teacher`` would have done in each of its
    states: ``(episode, labels)``, ``labels`` ``(T, n)`` int64 (-1 on empty slots; ``None``
    without a teacher). The teacher sees every state the policy reached (its observations and
    masks, from the warm-up on), so a rule that keeps a history keeps the one of this episode;
    it never acts. Without a teacher, exactly :func:`collect_episode`. (DAgger's data:
    :mod:`training.dagger`.)"""
    start_episode(env, policy, seed, teacher)
    # Each state's observations and masks are read once: stored (stacked, a copy) and given to
    # the policy's next decision.
    seen, allowed = env.get_obs(), env.get_avail_actions()
    obs, avail, vehicles = [np.stack(seen)], [np.stack(allowed)], []
    vehicles.append(list(env.holders))
    actions, labels, fallback, rewards, collisions = [], [], [], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        holders = list(env.holders)
        chosen = policy.act(seen, allowed, holders)
        if teacher is not None:
            advised = teacher.act(seen, allowed, holders)
            labels.append([a if v is not None else -1
                           for a, v in zip(advised, holders, strict=True)])
        reward, terminated, info = env.step(chosen)
        truncated = info["truncated"]
        actions.append([a if v is not None else -1 for a, v in zip(chosen, holders, strict=True)])
        fallback.append([False] * env.n_agents)
        rewards.append(reward)
        collisions.append(info["collisions"])
        seen, allowed = env.get_obs(), env.get_avail_actions()
        obs.append(np.stack(seen))
        avail.append(np.stack(allowed))
        vehicles.append(list(env.holders))
    episode = Episode(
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
    return episode, (np.asarray(labels, dtype=np.int64) if teacher is not None else None)


def run_episodes(
    policy: TeamPolicy | NetworkTeam,
    episodes: int,
    seed: int,
    config: EnvConfig,
    sumo_output_dir: Path | None = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes of ``policy`` and return one record per episode.

    Each record holds ``seed``, the metrics of :mod:`sim_bridge.metrics` and the per-step
    ``speed_series`` and ``fuel_series`` (``None`` where the road was empty), from step 0 (the
    warm-up is driven but not recorded). Under a road side
    and a policy that has preferences (a network, a rule; not ``random``), also the shield's
    interventions: ``interventions_per_vehicle`` (decisions where the action the policy would
    have taken under the paper's mask alone, :meth:`IntersectionEnv.paper_masks`, was not the
    one it took under the shield's, per vehicle it drove) and ``intervention_share`` (the same
    per decision).
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    env = IntersectionEnv(config, sumo_output_dir=sumo_output_dir)
    count_interventions = config.shielded and config.cav_driver == "policy"
    records = []
    try:
        for k in range(episodes):
            episode_seed = seed + k
            start_episode(env, policy, episode_seed)
            done = False
            overridden = decided = 0
            driven: set[str] = set()
            while not done:
                actions = policy.act(env.get_obs(), env.get_avail_actions(), env.holders)
                if count_interventions:
                    preferred = policy.preferred(env.paper_masks())
                    for slot in env.policy_slots():
                        if preferred[slot] is not None:
                            decided += 1
                            overridden += preferred[slot] != actions[slot]
                            driven.add(cast(str, env.holders[slot]))
                _, terminated, info = env.step(actions)
                done = terminated or info["truncated"]
            record: dict[str, Any] = {"seed": episode_seed, **info["episode"]}
            if count_interventions and decided:
                record["interventions_per_vehicle"] = overridden / len(driven)
                record["intervention_share"] = overridden / decided
            record["speed_series"] = _nan_to_none(env.metrics.speed_series)
            record["fuel_series"] = _nan_to_none(env.metrics.fuel_series)
            records.append(record)
            if progress:
                print(
                    f"  episode {k + 1}/{episodes} seed {episode_seed}: "
                    f"speed {record['avg_speed_mps']:.2f} m/s, "
                    f"collisions {record['collisions']}",
                    file=sys.stderr,
                    flush=True,
                )
    finally:
        env.close()
    return records


def _nan_to_none(values: list[float]) -> list[float | None]:
    return [None if math.isnan(v) else v for v in values]
