"""A start from a rule (``cav-train --init-from RULE``): the run begins where the rule is.

Why: learning from nothing ends near the greedy rule and below it (measured: at 30 k steps the
PPO actors are still nearly uniform; QMIX at 480-600 k steps stays under ``accelerate``). Starting
from the rule, as jump-start RL (Uchendu et al., ICML 2023) and DQfD (Hester et al., AAAI 2018)
do, every run begins at first-come-first-served and only has to find what beats it.

What it does, before the first RL episode of a new run (a resumed run already holds the result):

1. **Demonstrations.** The rule drives ``init_episodes`` episodes of the run's own scenario
   (its density, warm-up, road side, observation and reward), seeded by :func:`clone_seed` on the
   training stream (apart from the RL episodes' seeds, and never an evaluation seed); a further
   :data:`CHECK_EPISODES` episodes are kept out of the fit to measure the agreement on.
2. **The fit** (value methods), ``init_updates`` steps of Adam (its own optimiser: the run's
   optimiser, learning-rate schedule and update count start fresh afterwards) on batches of those
   episodes, of DQfD's loss: the method's own TD loss (the agent network and the mixer: the mixer
   learns the rule's returns, so the values RL starts from are the rule's) plus
   :data:`MARGIN_WEIGHT` times its large-margin term on the agent network,

   ``J_E = mean over decisions of [ max_a (Q_i(a) + m [a != a_E]) - Q_i(a_E) ]``

   over available actions ``a`` (``a_E`` the rule's action, ``m`` = :data:`MARGIN`), which is
   zero exactly when the rule's action is the greedy one by at least ``m``. The target networks
   are copied every :data:`TARGET_EVERY` steps and at the end.
3. **The check.** The share of the held-out episodes' decisions (occupied slots) where the
   network's masked greedy action is the rule's: written to ``init.json`` in the run folder with
   the rule, the seeds and the losses, and the starting weights to ``checkpoints/init``.

Only the value methods take a start from a rule here: for ``mappo`` the actor would also need
its entropy kept (a cloned actor is nearly deterministic, and PPO explores only through it), which
is not built; the trainer refuses the combination.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cav_core.seeds import TRAINING
from cav_core.spec import CavSpec
from cav_nodes.policies import RULE_POLICIES, TeamPolicy
from msgs_schema.episode import Episode
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from training.learner import Learner
from training.replay import Batch, collate
from training.rollout import collect_episode

INIT_RULES = (*RULE_POLICIES, "keep")
"""The rules a run can start from."""
MARGIN = 1.0
"""DQfD's margin ``m``: how far above every other available action the rule's keeps its value."""
TARGET_EVERY = 50
"""Fit steps between two copies of the target networks."""
CHECK_EPISODES = 8
"""Demonstration episodes kept out of the fit, to measure the agreement on."""
BATCH_EPISODES = 16
"""Episodes per fit step."""
LR = 2e-3
"""The fit's Adam learning rate."""
MARGIN_WEIGHT = 30.0
"""Weight of the margin term against the TD loss (DQfD's lambda_2)."""


def clone_seed(run_seed: int, episode: int) -> int:
    """The seed of demonstration episode ``episode`` of run ``run_seed``: a hash into the
    training stream, in another namespace than :func:`cav_core.seeds.training_seed`."""
    if run_seed < 0 or episode < 0:
        raise ValueError(f"run seed {run_seed} and episode {episode} must be >= 0")
    digest = hashlib.blake2b(f"clone:{run_seed}:{episode}".encode(), digest_size=8).digest()
    return TRAINING.first + int.from_bytes(digest, "big") % TRAINING.size


def demonstrations(rule: str, env_config: EnvConfig, seeds: list[int]) -> list[Episode]:
    """Episodes of ``rule`` driving every slot of ``env_config``'s scenario, one per seed."""
    env = IntersectionEnv(env_config)
    try:
        team = TeamPolicy.build(rule, spec=env.spec)
        return [collect_episode(env, team, seed) for seed in seeds]
    finally:
        env.close()


def decisions_of(batch: Batch, spec: CavSpec) -> torch.Tensor:
    """Where the rule decided, ``(B, T, n)`` bool: occupied slots of transitions the learner
    trains on (``filled``). The observation's ``occupied`` entry marks them."""
    occupied = batch.obs[:, :-1, :, spec.obs_fields.index("occupied")] > 0.5
    return occupied & (batch.filled > 0).unsqueeze(-1)


def margin_loss(qs: torch.Tensor, batch: Batch, decided: torch.Tensor,
                over_all: bool = False, labels: torch.Tensor | None = None) -> torch.Tensor:
    """DQfD's large-margin term (module docstring) over the ``decided`` entries; ``qs`` the agent
    network's ``(B, T+1, n, A)``. ``over_all``: against every action, not only the available.
    ``labels`` ``(B, T, n)``: the demonstrated actions when they are not the ones taken (DAgger's
    teacher, :mod:`training.dagger`); by default ``batch.actions``."""
    q = qs[:, :-1]  # (B, T, n, A)
    taken = (batch.actions if labels is None else labels).unsqueeze(-1)  # (B, T, n, 1)
    margins = torch.full_like(q, MARGIN).scatter(-1, taken, 0.0)
    if over_all:
        best = (q + margins).max(dim=-1).values  # (B, T, n)
    else:
        available = batch.avail[:, :-1] > 0
        best = (q + margins).masked_fill(~available, float("-inf")).max(dim=-1).values
    gap = best - q.gather(-1, taken).squeeze(-1)
    weight = decided.float()
    return (gap * weight).sum() / weight.sum().clamp(min=1.0)


@torch.no_grad()
def agreement(learner: Learner, episodes: list[Episode], spec: CavSpec) -> float:
    """Share of the decisions of ``episodes`` where the agent network's masked greedy action is
    the one taken in them (the rule's); the GRU is unrolled as the CAV node runs it."""
    batch = collate(episodes).to(learner.device)
    qs = learner.agent_qs(learner.agent, batch)[:, :-1]  # (B, T, n, A)
    greedy = qs.masked_fill(batch.avail[:, :-1] == 0, float("-inf")).argmax(dim=-1)
    decided = decisions_of(batch, spec)
    same = (greedy == batch.actions) & decided
    return float(same.sum()) / max(1, int(decided.sum()))


@dataclass(frozen=True)
class InitReport:
    """What ``init.json`` records of a start from a rule."""

    rule: str
    fit_seeds: list[int]
    check_seeds: list[int]
    updates: int
    agreement_fit: float
    agreement_check: float
    td_loss: float
    margin_loss: float

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def fit_steps(learner: Learner, sample: Callable[[np.random.Generator],
                                                 tuple[Batch, torch.Tensor | None]],
              spec: CavSpec, rng: np.random.Generator, updates: int, margin_over_all: bool,
              td_weight: float = 1.0) -> tuple[float, float]:
    """``updates`` steps of Adam (:data:`LR`, its own optimiser) on ``td_weight`` times the
    method's TD loss plus :data:`MARGIN_WEIGHT` times the margin term, on the batches ``sample``
    draws (with the labels the margin pulls towards; ``None``: the actions taken); returns the
    last TD and margin losses. Targets are copied every :data:`TARGET_EVERY` steps and at the
    end. The one fit loop of the start (:func:`fit_to_demonstrations`) and of DAgger
    (:mod:`training.dagger`)."""
    params = list(learner.agent.parameters()) + (
        list(learner.mixer.parameters()) if learner.mixer is not None else [])
    optimiser = torch.optim.Adam(params, lr=LR)
    td_value = margin_value = float("nan")
    for step in range(updates):
        batch, labels = sample(rng)
        batch = batch.to(learner.device)
        td, parts = learner.loss(batch)
        margin = margin_loss(parts["qs"], batch, decisions_of(batch, spec), margin_over_all,
                             labels=None if labels is None else labels.to(learner.device))
        optimiser.zero_grad()
        (td_weight * td + MARGIN_WEIGHT * margin).backward()
        torch.nn.utils.clip_grad_norm_(params, learner.config.grad_clip)
        optimiser.step()
        td_value, margin_value = float(td.detach()), float(margin.detach())
        if (step + 1) % TARGET_EVERY == 0:
            learner.sync_targets()
    learner.sync_targets()
    return td_value, margin_value


def fit_to_demonstrations(learner: Learner, fit: list[Episode], check: list[Episode],
                          spec: CavSpec, run_seed: int, updates: int,
                          margin_over_all: bool = False) -> tuple[float, float, float, float]:
    """``updates`` steps of DQfD's loss (module docstring) on batches of ``fit``; returns the
    agreement on ``fit`` and on ``check``, and the last TD and margin losses. The learner's own
    optimiser and schedule are left as they are, its targets are synchronised.

    ``margin_over_all``: the margin term compares the demonstrated action with every action, not
    only those its recorded mask allowed (for demonstrations recorded under a road side whose
    masks the network will not have: without one, it must still prefer what was done)."""
    def sample(rng: np.random.Generator) -> tuple[Batch, None]:
        chosen = rng.choice(len(fit), size=min(BATCH_EPISODES, len(fit)), replace=False)
        return collate([fit[i] for i in chosen]), None

    td_value, margin_value = fit_steps(learner, sample, spec, np.random.default_rng([run_seed, 23]),
                                       updates, margin_over_all)
    return (agreement(learner, fit, spec), agreement(learner, check, spec), td_value,
            margin_value)


def start_from_rule(learner: Learner, rule: str, env_config: EnvConfig, spec: CavSpec,
                    run_seed: int, episodes: int, updates: int
                    ) -> tuple[InitReport, list[Episode]]:
    """Fit ``learner`` (agent network and mixer) to ``rule`` on its demonstrations (module
    docstring) and return what happened and the demonstrations fitted (what DAgger starts
    from); the learner's own optimiser and schedule are left as they are, its targets are
    synchronised."""
    if rule not in INIT_RULES:
        raise ValueError(f"--init-from {rule!r}: expected one of {INIT_RULES}")
    if episodes < 1 or updates < 0:
        raise ValueError(f"--init-episodes {episodes} must be >= 1, --init-updates {updates} >= 0")
    fit_seeds = [clone_seed(run_seed, k) for k in range(episodes)]
    check_seeds = [clone_seed(run_seed, episodes + k) for k in range(CHECK_EPISODES)]
    fit = demonstrations(rule, env_config, fit_seeds)
    check = demonstrations(rule, env_config, check_seeds)
    fit_agree, check_agree, td, margin = fit_to_demonstrations(
        learner, fit, check, spec, run_seed, updates)
    return InitReport(
        rule=rule, fit_seeds=fit_seeds, check_seeds=check_seeds, updates=updates,
        agreement_fit=fit_agree, agreement_check=check_agree, td_loss=td, margin_loss=margin,
    ), fit


def start_from_bags(learner: Learner, episodes: list[Episode], spec: CavSpec, run_seed: int,
                    updates: int, bags: str) -> tuple[InitReport, list[Episode]]:
    """Fit ``learner`` to the episodes recorded in bags (what the vehicles did: the actions
    after the road side's decisions, with the margin over every action); the last
    :data:`CHECK_EPISODES` (in seed order) are kept out of the fit to measure the agreement on,
    unless there are too few. Returns what happened and the episodes fitted (what DAgger
    starts from), as :func:`start_from_rule` does."""
    if not episodes or updates < 0:
        raise ValueError(f"--init-bags {bags}: no episode, or --init-updates {updates} < 0")
    ordered = sorted(episodes, key=lambda e: e.seed)
    held = CHECK_EPISODES if len(ordered) > 2 * CHECK_EPISODES else 0
    fit, check = ordered[:len(ordered) - held], ordered[len(ordered) - held:] or ordered
    fit_agree, check_agree, td, margin = fit_to_demonstrations(
        learner, fit, check, spec, run_seed, updates, margin_over_all=True)
    return InitReport(
        rule=f"bags:{bags}", fit_seeds=[e.seed for e in fit],
        check_seeds=[e.seed for e in check] if held else [], updates=updates,
        agreement_fit=fit_agree, agreement_check=check_agree, td_loss=td, margin_loss=margin,
    ), fit
