"""Baseline policies, the floor every learnt policy is compared with.

A policy maps the per-agent observations and action masks of one step to one action per agent.
All three run through the same environment as a learnt policy would:

- ``sumo``: the slot vehicles are driven by SUMO's own junction logic and IDM car-following, as if
  they were human vehicles (the environment is built with ``cav_driver="sumo"``, so the no-op is
  the only action and this policy always takes it);
- ``random``: uniform over the available actions, from its own seeded generator;
- ``keep``: the no-op (keep the current speed) wherever the mask allows it, otherwise the mildest
  available deceleration (the mask forbids the no-op only when a vehicle is too close to its
  leader).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from msgs_schema.actions import ACCELERATIONS_MPS2, NOOP_ACTION

BASELINE_POLICIES = ("sumo", "random", "keep")


class Policy(Protocol):
    """What the evaluation loop needs of a policy."""

    name: str
    cav_driver: str
    """``policy`` if the actions drive the vehicles, ``sumo`` if SUMO drives them."""

    def reset(self, seed: int) -> None:
        """Called at the start of every episode with the episode's seed."""

    def act(self, observations: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> list[int]:
        """One action index per agent; each must be available in its mask."""


def _mildest_available(mask: np.ndarray) -> int:
    available = np.flatnonzero(mask)
    return int(min(available, key=lambda i: abs(ACCELERATIONS_MPS2[i])))


class KeepPolicy:
    """No-op where available, else the available action closest to zero acceleration."""

    name = "keep"
    cav_driver = "policy"

    def reset(self, seed: int) -> None:
        del seed

    def act(self, observations: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> list[int]:
        return [NOOP_ACTION if m[NOOP_ACTION] else _mildest_available(m) for m in masks]


class SumoPolicy(KeepPolicy):
    """SUMO drives the slot vehicles; the agents' only action is the no-op."""

    name = "sumo"
    cav_driver = "sumo"


class RandomPolicy:
    """Uniform over available actions; the generator is reseeded from each episode's seed, so an
    episode's actions depend on its seed only."""

    name = "random"
    cav_driver = "policy"

    def __init__(self, seed_offset: int = 0) -> None:
        self.seed_offset = seed_offset
        self._rng = np.random.default_rng(seed_offset)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng([seed, self.seed_offset])

    def act(self, observations: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> list[int]:
        return [int(self._rng.choice(np.flatnonzero(m))) for m in masks]


def make_policy(name: str) -> Policy:
    """Build a baseline policy by name (``sumo``, ``random`` or ``keep``)."""
    if name == "sumo":
        return SumoPolicy()
    if name == "random":
        return RandomPolicy()
    if name == "keep":
        return KeepPolicy()
    raise ValueError(
        f"unknown policy {name!r}: expected one of {BASELINE_POLICIES} "
        "(checkpoint policies arrive with the trainer)"
    )
