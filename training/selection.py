"""Which greedy evaluation of a run becomes its ``best`` checkpoint.

The paper keeps "the policy with the maximum reward and the minimum number of collisions". Read
literally (fewest mean collisions, then highest reward) on a few selection episodes, that rule is
decided by noise: evaluations whose collision counts differ by less than their sampling error are
ordered by chance, and a barely-trained early network that happened to collide least wins over
every later one. This module's rule keeps the paper's priorities and respects the noise:

1. the *fewest* is the evaluation with the lowest mean collisions per episode (ties: the higher
   reward, then the later);
2. the *candidates* are the evaluations whose collisions are not worse than the fewest's beyond
   its 95 % confidence interval: every evaluation runs the same selection seeds, so the test is
   on the paired per-episode differences, ``mean(c_e - c_fewest) <= z * sd / sqrt(n)``;
3. the *top* is the candidate with the highest mean episode reward; ``best`` is the latest
   candidate whose reward is not below the top's beyond the 95 % interval of their paired
   per-episode differences (ties in the noise go to the more-trained network).

So an early network is chosen only if every later one collides more beyond the noise, or earns
less reward beyond it; a real lead in collisions or in reward still decides. Pure Python and
NumPy: no torch, SUMO or ROS.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_bridge.stats import mean_ci95

Z_95 = 1.959963984540054
"""The two-sided 95 % normal quantile."""


@dataclass(frozen=True)
class Evaluation:
    """One greedy evaluation: per-episode figures on the selection seeds, in seed order."""

    index: int
    """Its position in the run's order of evaluations (0 first)."""
    env_steps: int
    seeds: tuple[int, ...]
    collisions: tuple[float, ...]
    rewards: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.seeds or not len(self.seeds) == len(self.collisions) == len(self.rewards):
            raise ValueError(f"evaluation {self.index}: seeds, collisions and rewards must be "
                             f"non-empty and of one length")

    @property
    def mean_collisions(self) -> float:
        return float(np.mean(self.collisions))

    @property
    def mean_reward(self) -> float:
        return float(np.mean(self.rewards))

    def as_dict(self) -> dict[str, Any]:
        return {"index": self.index, "env_steps": self.env_steps, "seeds": list(self.seeds),
                "collisions": list(self.collisions), "rewards": list(self.rewards)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Evaluation:
        return cls(int(data["index"]), int(data["env_steps"]),
                   tuple(int(s) for s in data["seeds"]),
                   tuple(float(c) for c in data["collisions"]),
                   tuple(float(r) for r in data["rewards"]))


def excess_collisions(evaluation: Evaluation, fewest: Evaluation) -> tuple[float, float]:
    """``(mean, half-width of its 95 % interval)`` of ``evaluation``'s collisions minus
    ``fewest``'s (:func:`paired_excess`)."""
    return paired_excess(evaluation, fewest, "collisions")


def paired_excess(evaluation: Evaluation, other: Evaluation, figure: str) -> tuple[float, float]:
    """``(mean, half-width of its 95 % interval)`` of ``evaluation``'s ``figure``
    (``collisions`` or ``rewards``) minus ``other``'s: paired per episode when both ran the same
    seeds, otherwise as two independent samples. One episode has no spread: half-width 0."""
    a = np.asarray(getattr(evaluation, figure), dtype=float)
    b = np.asarray(getattr(other, figure), dtype=float)
    if evaluation.seeds == other.seeds:
        diff = a - b
        spread = float(np.std(diff, ddof=1)) / math.sqrt(diff.size) if diff.size > 1 else 0.0
        return float(diff.mean()), Z_95 * spread
    var = sum(float(np.var(x, ddof=1)) / x.size for x in (a, b) if x.size > 1)
    return float(a.mean() - b.mean()), Z_95 * math.sqrt(var)


def candidates(evaluations: Sequence[Evaluation]) -> list[Evaluation]:
    """The evaluations whose collisions are within the noise of the fewest's (rule 2)."""
    if not evaluations:
        return []
    fewest = min(evaluations, key=lambda e: (e.mean_collisions, -e.mean_reward, -e.index))
    out = []
    for evaluation in evaluations:
        mean, half = excess_collisions(evaluation, fewest)
        if mean <= half + 1e-12:
            out.append(evaluation)
    return out


def select_best(evaluations: Sequence[Evaluation]) -> Evaluation:
    """The evaluation whose networks are the run's ``best`` (the module's rule)."""
    if not evaluations:
        raise ValueError("no evaluation to select from")
    chosen = candidates(evaluations)
    top = max(chosen, key=lambda e: (e.mean_reward, e.index))
    tied = [e for e in chosen if -paired_excess(e, top, "rewards")[0]
            <= paired_excess(e, top, "rewards")[1] + 1e-12]
    return max(tied, key=lambda e: e.index)


def kept_what_it_found(collisions: tuple[float, float], reward: tuple[float, float]) -> bool:
    """The verdict on ``best`` against ``last`` from the ``(mean, 95 % half-width)`` of their
    per-episode differences ``best - last`` on the same held-out episodes: not more collisions
    beyond the interval and, where the collisions do not differ beyond it, not less reward beyond
    its interval (the selection rule's priorities). A mean on the interval's edge is within it."""
    if collisions[0] > collisions[1]:
        return False
    if collisions[0] < -collisions[1]:
        return True
    return not reward[0] < -reward[1]


def best_not_worse(collision_diffs: Sequence[float], reward_diffs: Sequence[float]) -> bool:
    """:func:`kept_what_it_found` of the per-episode differences ``best - last``."""
    return kept_what_it_found(mean_ci95(collision_diffs), mean_ci95(reward_diffs))
