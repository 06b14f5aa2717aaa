"""Which greedy evaluation of a run becomes its ``best`` checkpoint.

The paper keeps "the policy with the maximum reward and the minimum number of collisions". Read
literally (fewest mean collisions, then highest reward) on a few selection episodes, that rule is
decided by noise, and where the two figures pull apart it is decided by speed: without a road
side a slower network collides less, so "fewest collisions first" keeps a barely-trained, slow
network (measured on the schedules campaign: a 40 k-step network at 6.2 m/s, 563 less reward on
the held-out episodes than the run's last, was chosen for 0.7 fewer collisions). This module's
rule keeps the figures the paper names and trades neither for the other:

1. an evaluation *dominates* another if it is not worse in either figure (mean collisions per
   episode, mean episode reward) beyond the noise and better in at least one beyond it. Every
   evaluation runs the same selection seeds, so the noise is the interval of the paired
   per-episode differences; as each evaluation is compared with all the others, the interval is
   widened for that many comparisons (Bonferroni: the two-sided 95 % family-wise quantile, about
   3.2 for 38 evaluations), so a network that got lucky on 30 episodes does not dominate the
   others by chance;
2. ``best`` is the *latest* evaluation that no other dominates: the more-trained network, unless
   an earlier one is better in one figure and no worse in the other beyond the noise. Where the
   figures trade off (fewer collisions for less reward), neither network is better and the
   later is kept;
3. at the end of a run, a ``best`` other than the last evaluation is *confirmed* on further
   episodes of the selection stream that no evaluation ran (:data:`CONFIRM_EPISODES` from
   :data:`CONFIRM_FIRST`): it stays ``best`` only if it dominates the last networks there (a
   single comparison, 95 %); otherwise ``best`` becomes the last networks. Choosing one of 38 on
   the same 30 episodes favours the luckiest; the fresh episodes do not know which was chosen.

So ``best`` and ``last`` differ only where an earlier network is better on episodes its choice
never saw, and the held-out check (:func:`kept_what_it_found`: ``best`` not worse than ``last``
in either figure beyond the interval of their paired differences) is the same test on the
report seeds. Pure Python and NumPy: no torch, SUMO or ROS.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from cav_core.seeds import CONFIRM_FIRST
from sim_bridge.stats import mean_ci95

Z_95 = 1.959963984540054
"""The two-sided 95 % normal quantile."""
CONFIRM_EPISODES = 100
"""Episodes of the end-of-run confirmation of a ``best`` other than the last networks (rule 3),
from :data:`~cav_core.seeds.CONFIRM_FIRST`."""
__all__ = ["CONFIRM_EPISODES", "CONFIRM_FIRST", "Evaluation", "best_not_worse", "dominates",
           "dominators", "family_z", "kept_what_it_found", "outcome", "paired_excess",
           "select_best"]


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


def family_z(comparisons: int) -> float:
    """The two-sided normal quantile that keeps ``comparisons`` tests at 95 % together
    (Bonferroni): 1.96 for one, 3.2 for 37."""
    return NormalDist().inv_cdf(1.0 - 0.025 / max(1, comparisons))


def outcome(collisions: tuple[float, float], reward: tuple[float, float]) -> str:
    """How one network compares with another from the ``(mean, half-width)`` of their
    differences (first minus second) in collisions and in reward: ``better`` (not worse in
    either beyond its interval, better in one), ``worse`` (the mirror), ``trade`` (better in
    one, worse in the other) or ``no difference``. A mean on the interval's edge is within it.
    The one comparison of two networks: :func:`dominates`, :func:`kept_what_it_found` and the
    campaign reports' verdicts read it."""
    fewer = collisions[0] < -collisions[1] - 1e-12
    more = collisions[0] > collisions[1] + 1e-12
    higher = reward[0] > reward[1] + 1e-12
    lower = reward[0] < -reward[1] - 1e-12
    if fewer or higher:
        return "trade" if more or lower else "better"
    return "worse" if more or lower else "no difference"


def dominates(a: Evaluation, b: Evaluation, z: float = Z_95) -> bool:
    """Whether ``a`` is better than ``b`` beyond the noise (:func:`outcome` at ``z`` standard
    errors of their paired differences; rule 1)."""
    scale = z / Z_95
    collisions, c_half = paired_excess(a, b, "collisions")
    reward, r_half = paired_excess(a, b, "rewards")
    return outcome((collisions, c_half * scale), (reward, r_half * scale)) == "better"


def dominators(evaluations: Sequence[Evaluation]) -> dict[int, list[int]]:
    """For each evaluation's index, the indices of the evaluations that dominate it at the
    family-wise interval of the sequence (:func:`family_z` of ``len - 1`` comparisons)."""
    z = family_z(len(evaluations) - 1)
    return {e.index: [f.index for f in evaluations if f is not e and dominates(f, e, z)]
            for e in evaluations}


def select_best(evaluations: Sequence[Evaluation],
                beaten: dict[int, list[int]] | None = None) -> Evaluation:
    """The evaluation whose networks are the run's ``best`` before its confirmation: the latest
    that no other dominates (rules 1-2). Should every one be dominated (the relation need not
    be transitive), the latest of those with the fewest dominators. ``beaten``: the
    :func:`dominators` of ``evaluations``, when the caller has them already."""
    if not evaluations:
        raise ValueError("no evaluation to select from")
    if beaten is None:
        beaten = dominators(evaluations)
    fewest = min(len(v) for v in beaten.values())
    return max((e for e in evaluations if len(beaten[e.index]) == fewest),
               key=lambda e: e.index)


def kept_what_it_found(collisions: tuple[float, float], reward: tuple[float, float]) -> bool:
    """The verdict on ``best`` against ``last`` from the ``(mean, 95 % half-width)`` of their
    per-episode differences ``best - last`` on the same held-out episodes: not more collisions
    beyond the interval and not less reward beyond its interval (neither figure traded for the
    other, as in the selection rule; :func:`outcome` better or no difference)."""
    return outcome(collisions, reward) in ("better", "no difference")


def best_not_worse(collision_diffs: Sequence[float], reward_diffs: Sequence[float]) -> bool:
    """:func:`kept_what_it_found` of the per-episode differences ``best - last``."""
    return kept_what_it_found(mean_ci95(collision_diffs), mean_ci95(reward_diffs))
