"""The episode schema: what a recorded bag or an in-process rollout decodes into.

One :class:`Episode` holds ``T`` transitions of ``n`` agents (``T <= episode_steps``):

=================  ======================  ===============================================
field              shape, dtype            meaning
=================  ======================  ===============================================
``obs``            ``(T+1, n, 10)`` f32    observation of each state (layout: observation)
``avail``          ``(T+1, n, 7)`` i8      action mask of each state
``actions``        ``(T, n)`` i64          action applied in each transition; ``-1`` for an
                                           empty slot or a step driven by the fallback
``fallback``       ``(T, n)`` bool         the safe fallback drove the slot (not the agent's
                                           own action: not to be trained on as such)
``reward``         ``(T,)`` f64            team reward of each transition (unclipped)
``collisions``     ``(T,)`` i64            collision events of each transition
``vehicles``       ``(T+1, n)`` object     vehicle id holding each slot (``None``: empty)
``terminated``     bool                    the last transition ended the episode for good
``truncated``      bool                    it ended by the step limit (bootstrap from it)
``seed``           int                     the episode's SUMO seed
=================  ======================  ===============================================

The global state of step ``t`` is ``obs[t].reshape(-1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    seed: int
    obs: np.ndarray
    avail: np.ndarray
    actions: np.ndarray
    fallback: np.ndarray
    reward: np.ndarray
    collisions: np.ndarray
    vehicles: np.ndarray
    terminated: bool
    truncated: bool

    def __post_init__(self) -> None:
        t = self.actions.shape[0]
        n = self.actions.shape[1] if self.actions.ndim == 2 else 0
        expected = {
            "obs": (t + 1, n),
            "avail": (t + 1, n),
            "fallback": (t, n),
            "reward": (t,),
            "collisions": (t,),
            "vehicles": (t + 1, n),
        }
        for name, prefix in expected.items():
            shape = getattr(self, name).shape
            if shape[: len(prefix)] != prefix:
                raise ValueError(f"episode field {name} has shape {shape}, expected {prefix}...")

    @property
    def length(self) -> int:
        """Number of transitions ``T``."""
        return int(self.actions.shape[0])

    @property
    def state(self) -> np.ndarray:
        """Global states, ``(T+1, n * obs_dim)``."""
        return self.obs.reshape(self.obs.shape[0], -1)

    def equals(self, other: Episode) -> list[str]:
        """Names of the fields that differ (empty: the episodes are identical, bit for bit)."""
        differ = []
        for name in ("obs", "avail", "actions", "fallback", "reward", "collisions", "vehicles"):
            a, b = getattr(self, name), getattr(other, name)
            if a.shape != b.shape or not np.array_equal(a, b):
                differ.append(name)
        for name in ("seed", "terminated", "truncated"):
            if getattr(self, name) != getattr(other, name):
                differ.append(name)
        return differ
