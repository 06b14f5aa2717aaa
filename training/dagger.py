"""DAgger after a start from a rule or from bags (``cav-train --dagger RULE``).

Why: a network fitted to a rule's (or the recorded road side's) episodes has only seen the states
the demonstrations went through. Where it errs, it reaches states no demonstration holds, and
errs more (measured, no road side, 150 veh/h/lane: a clone that takes the demonstrated action in
97.4 % of held-out decisions still collides 2.6 times per episode, against the rule's 0.01). DAgger
(Ross, Gordon & Bagnell, AISTATS 2011) asks the teacher what it would have done in the states the
network reaches itself, and fits to those answers too.

What it does, after the start's fit and before the first RL episode of a new run:

1. **Rollouts.** The network drives :data:`DEFAULT_EPISODES` episodes (``--dagger-episodes``) of
   the run's own scenario, greedy, seeded by :func:`dagger_seed` on the training stream (apart
   from the RL and demonstration episodes, never an evaluation seed). The teacher rule sees every
   state the network reached (its own history included: ``v2v-fcfs`` keeps one) and says what it
   would have done; it never acts (:func:`training.rollout.collect_labelled_episode`).
2. **The fit.** ``--init-updates`` steps on batches drawn from everything so far (the start's
   demonstrations and every round's rollouts) of the large-margin term towards the teacher's
   answers (:func:`training.imitate.margin_loss` with ``labels``) on the agent network, plus
   :data:`TD_WEIGHT` times the TD loss on the transitions as they happened. Why so small a TD
   weight: the network's own early episodes hold collisions (``alpha_collision`` 200), and their
   TD loss, at weight 1 as in the start's fit, drowned the margin (measured, no road side, 150:
   TD loss about 100 against a margin loss that grew from 0.11 to 0.35 over three rounds, and
   the share of the network's own decisions where it did what the teacher would have stayed at
   76-80 %). The mixer learns its values in the RL that follows.
3. Rounds repeat (``--dagger-rounds``); after the last fit one more set of rollouts measures the
   result. Each set's share of decisions where the network did what the teacher would have done,
   the share of the teacher's braking decisions where it did not brake (:func:`missed_brakes`),
   its collisions per episode and its reward per episode go to ``init.json`` (``dagger``), so the
   record shows whether the rounds converge.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cav_core.seeds import TRAINING
from cav_core.spec import CavSpec
from cav_nodes.policies import RULE_POLICIES, NetworkTeam, TeamPolicy
from msgs_schema.actions import ACCELERATIONS_MPS2
from msgs_schema.episode import Episode
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from training.imitate import BATCH_EPISODES, fit_steps
from training.learner import Learner
from training.replay import Batch, collate
from training.rollout import collect_labelled_episode

DAGGER_TEACHERS = RULE_POLICIES
"""The rules that can label the network's states."""
DEFAULT_EPISODES = 32
"""Rollouts per round."""
TD_WEIGHT = 0.01
"""Weight of the TD loss against the margin term in DAgger's fit (module docstring)."""


def dagger_seed(run_seed: int, round_index: int, episode: int) -> int:
    """The seed of rollout ``episode`` of round ``round_index`` of run ``run_seed``: a hash into
    the training stream, in its own namespace (``dagger:``)."""
    if min(run_seed, round_index, episode) < 0:
        raise ValueError(f"run seed {run_seed}, round {round_index} and episode {episode} must "
                         f"be >= 0")
    digest = hashlib.blake2b(f"dagger:{run_seed}:{round_index}:{episode}".encode(),
                             digest_size=8).digest()
    return TRAINING.first + int.from_bytes(digest, "big") % TRAINING.size


@dataclass(frozen=True)
class Labelled:
    """An episode as it happened and what the teacher would have done in each of its states,
    ``labels`` ``(T, n)`` (-1 on empty slots)."""

    episode: Episode
    labels: np.ndarray


def demonstrated(episodes: list[Episode]) -> list[Labelled]:
    """Demonstrations as :class:`Labelled`: what was done is what is taught."""
    return [Labelled(e, np.asarray(e.actions, dtype=np.int64)) for e in episodes]


def rollouts(learner: Learner, teacher: str, env_config: EnvConfig, seeds: list[int]
             ) -> list[Labelled]:
    """The learner's agent network drives one greedy episode per seed; ``teacher`` labels it."""
    env = IntersectionEnv(env_config)
    was_training = learner.agent.training
    try:
        student = NetworkTeam(learner.agent)  # reads the weights at each episode's reset
        rule = TeamPolicy.build(teacher, spec=env.spec)
        out = []
        for seed in seeds:
            episode, labels = collect_labelled_episode(env, student, rule, seed)
            assert labels is not None  # a teacher was given
            out.append(Labelled(episode, labels))
        return out
    finally:
        env.close()
        learner.agent.train(was_training)


def agreement_of(data: list[Labelled]) -> float:
    """Share of the decisions (occupied slots) where what was done is the teacher's answer."""
    same = decided = 0
    for item in data:
        occupied = item.labels >= 0
        decided += int(occupied.sum())
        same += int(((item.episode.actions == item.labels) & occupied).sum())
    return same / max(1, decided)


def missed_brakes(data: list[Labelled]) -> float:
    """Share of the decisions where the teacher would have braked and what was done did not
    brake: the error that ends in a collision (holding or accelerating where the teacher brakes
    is entering what it keeps clear), unlike most others (at the limit speed, +3.5 and 0 m/s^2
    drive alike)."""
    accelerations = np.asarray(ACCELERATIONS_MPS2)
    braking = missed = 0
    for item in data:
        taught = (item.labels >= 0) & (accelerations[np.maximum(item.labels, 0)] < 0)
        done = accelerations[np.maximum(item.episode.actions, 0)]
        braking += int(taught.sum())
        missed += int((taught & (done >= 0)).sum())
    return missed / max(1, braking)


def labels_tensor(data: list[Labelled]) -> torch.Tensor:
    """The teacher's answers padded as :func:`training.replay.collate` pads the actions,
    ``(B, T, n)`` int64 (padding and empty slots: action 0, outside every decision)."""
    horizon = max(item.episode.length for item in data)
    n = data[0].labels.shape[1]
    out = np.zeros((len(data), horizon, n), np.int64)
    for i, item in enumerate(data):
        out[i, : item.episode.length] = np.maximum(item.labels, 0)
    return torch.from_numpy(out)


def fit_labelled(learner: Learner, data: list[Labelled], spec: CavSpec, run_seed: int,
                 updates: int, round_index: int, margin_over_all: bool) -> tuple[float, float]:
    """``updates`` steps of the margin towards the labels plus :data:`TD_WEIGHT` times the TD
    loss on batches of ``data`` (:func:`training.imitate.fit_steps`); returns the last TD and
    margin losses."""
    def sample(rng: np.random.Generator) -> tuple[Batch, torch.Tensor]:
        chosen = rng.choice(len(data), size=min(BATCH_EPISODES, len(data)), replace=False)
        picked = [data[i] for i in chosen]
        return collate([item.episode for item in picked]), labels_tensor(picked)

    return fit_steps(learner, sample, spec, np.random.default_rng([run_seed, 29, round_index]),
                     updates, margin_over_all, td_weight=TD_WEIGHT)


@dataclass(frozen=True)
class DaggerRound:
    """One set of rollouts: the network after ``round`` fits (0: the start's), on its own
    states. ``td_loss``/``margin_loss``: of the fit that followed (``None`` after the last)."""

    round: int
    seeds: list[int]
    agreement: float
    missed_brakes: float
    collisions_per_episode: float
    reward_per_episode: float
    td_loss: float | None
    margin_loss: float | None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def dagger(learner: Learner, teacher: str, env_config: EnvConfig, spec: CavSpec,
           run_seed: int, base: list[Episode], rounds: int, episodes: int, updates: int,
           margin_over_all: bool = False, progress: Any = None) -> list[DaggerRound]:
    """``rounds`` rounds of DAgger from the start's demonstrations ``base`` (module docstring);
    returns the ``rounds + 1`` measured rollout sets. ``progress``: called with each round."""
    if teacher not in DAGGER_TEACHERS:
        raise ValueError(f"--dagger {teacher!r}: expected one of {DAGGER_TEACHERS}")
    if rounds < 1 or episodes < 1 or updates < 0:
        raise ValueError(f"--dagger-rounds {rounds} and --dagger-episodes {episodes} must be "
                         f">= 1, --init-updates {updates} >= 0")
    data = demonstrated(base)
    report: list[DaggerRound] = []
    for index in range(rounds + 1):
        seeds = [dagger_seed(run_seed, index, k) for k in range(episodes)]
        fresh = rollouts(learner, teacher, env_config, seeds)
        td = margin = None
        if index < rounds:
            data.extend(fresh)
            td, margin = fit_labelled(learner, data, spec, run_seed, updates, index,
                                      margin_over_all)
        measured = DaggerRound(
            round=index, seeds=seeds, agreement=agreement_of(fresh),
            missed_brakes=missed_brakes(fresh),
            collisions_per_episode=float(np.mean([i.episode.collisions.sum() for i in fresh])),
            reward_per_episode=float(np.mean([i.episode.reward.sum() for i in fresh])),
            td_loss=td, margin_loss=margin,
        )
        report.append(measured)
        if progress is not None:
            progress(measured)
    return report
