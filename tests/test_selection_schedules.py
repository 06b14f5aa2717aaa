"""The trainer's ``best`` rule on synthetic evaluation sequences (:mod:`training.selection`), and
the schedules' units: the learning rate and the target copies after N updates."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.test_learner_fused import SMALL, random_batch
from training.config import TrainConfig
from training.learner import Learner, LearnerConfig, schedule_after
from training.registry import method
from training.selection import (
    Evaluation,
    dominates,
    dominators,
    family_z,
    kept_what_it_found,
    paired_excess,
    select_best,
)

SEEDS = tuple(range(1_000_000, 1_000_030))


def _evaluation(index: int, collisions, rewards) -> Evaluation:
    return Evaluation(index, 40_000 * (index + 1), SEEDS,
                      tuple(float(c) for c in collisions), tuple(float(r) for r in rewards))


def _sequence(rng: np.random.Generator, count: int, rate: float = 1.0) -> list[Evaluation]:
    """Evaluations of networks that collide at one rate (on the same seeds) while their reward
    climbs from 100 to 600: a run whose collisions are noise from start to end."""
    out = []
    for k in range(count):
        collisions = rng.poisson(rate, size=len(SEEDS))
        rewards = 100.0 + 500.0 * k / (count - 1) + rng.normal(0.0, 20.0, size=len(SEEDS))
        out.append(_evaluation(k, collisions, rewards))
    return out


def test_a_lucky_early_evaluation_does_not_win_by_noise() -> None:
    wins_early, paper_early = 0, 0
    for trial in range(50):
        evaluations = _sequence(np.random.default_rng(trial), 20)
        # The paper's rule read literally: fewest mean collisions, then reward.
        paper = min(evaluations, key=lambda e: (e.mean_collisions, -e.mean_reward))
        paper_early += paper.index < 10
        best = select_best(evaluations)
        wins_early += best.index < 10
        # nothing dominates best
        assert dominators(evaluations)[best.index] == []
    assert paper_early >= 15  # literal rule: about half the time an early, barely-trained one
    assert wins_early == 0


def test_an_early_slow_network_does_not_win_by_colliding_less() -> None:
    # Without a road side a slower network collides less: an early one with a real lead in
    # collisions but far less reward trades one figure for the other, and the later is kept.
    rng = np.random.default_rng(3)
    evaluations = _sequence(rng, 12, rate=2.0)
    slow = _evaluation(3, np.zeros(len(SEEDS)), np.full(len(SEEDS), 150.0))
    evaluations[3] = slow
    mean, half = paired_excess(evaluations[11], slow, "collisions")
    assert mean > half > 0  # its collision lead is real...
    assert not dominates(slow, evaluations[11])  # ...but it earns less
    assert select_best(evaluations).index == 11
    # An early network better in one figure and no worse in the other still wins.
    better = _evaluation(3, np.zeros(len(SEEDS)), np.asarray(evaluations[11].rewards) + 5.0)
    evaluations[3] = better
    assert dominates(better, evaluations[11], family_z(11))
    assert select_best(evaluations) is better


def test_on_a_plateau_the_latest_networks_win() -> None:
    late, last, literal_late = 0, 0, 0
    for trial in range(100):
        rng = np.random.default_rng(trial)
        # a converged run: the same collisions on the same seeds, rewards that differ by noise
        # only (each episode's reward is its seed's own plus a little per evaluation)
        collisions, reward = rng.poisson(1.0, 30), 600.0 + rng.normal(0.0, 80.0, 30)
        evaluations = [_evaluation(k, collisions, reward + rng.normal(0.0, 10.0, 30))
                       for k in range(15)]
        chosen = select_best(evaluations).index
        late += chosen >= 12
        last += chosen == 14
        literal_late += max(evaluations, key=lambda e: e.mean_reward).index >= 12
    assert last >= 90  # the family-wise interval: the last one nearly always (measured: 97)
    assert late >= 95
    assert literal_late <= 35  # the highest reward alone: any of the 15 (about 20 of 100)
    # ... unless an earlier one earns more beyond the noise
    evaluations[6] = _evaluation(6, evaluations[6].collisions,
                                 np.asarray(evaluations[6].rewards) + 100.0)
    assert select_best(evaluations).index == 6


def test_dominance_uses_paired_differences_and_ties_go_to_the_later() -> None:
    same = [_evaluation(k, np.ones(len(SEEDS)), np.full(len(SEEDS), 300.0)) for k in range(4)]
    assert select_best(same).index == 3
    # Paired: one extra collision on one seed of 30 is within the paired interval (mean 0.033,
    # half-width 1.96 x 0.18 / sqrt(30) = 0.066), so the reward decides.
    base = np.ones(len(SEEDS))
    one_more = base.copy()
    one_more[5] += 1.0
    a, b = _evaluation(0, base, np.full(30, 100.0)), _evaluation(1, one_more, np.full(30, 200.0))
    mean, half = paired_excess(b, a, "collisions")
    assert mean == pytest.approx(1 / 30)
    assert half == pytest.approx(1.96 * np.sqrt(1 / 30) / np.sqrt(30), rel=1e-3)
    assert dominates(b, a) and not dominates(a, b)
    assert select_best([a, b]) is b
    # Four extra collisions are beyond it: b collides more, a earns less; neither dominates,
    # and the later is kept.
    four_more = base.copy()
    four_more[:4] += 1.0
    c = _evaluation(1, four_more, np.full(30, 200.0))
    assert not dominates(a, c) and not dominates(c, a)
    assert select_best([a, c]) is c
    # ... while fewer collisions at the same reward dominate.
    d = _evaluation(1, four_more, np.full(30, 100.0))
    assert dominates(a, d) and select_best([a, d]) is a


def test_the_family_wise_quantile_and_the_verdict() -> None:
    assert family_z(1) == pytest.approx(1.96, abs=1e-3)
    assert family_z(37) == pytest.approx(3.205, abs=0.001)
    assert family_z(0) == family_z(1)
    # best - last: (mean, half-width) of the collisions and of the reward. Worse in either
    # beyond the interval is worse; on the edge is within it.
    assert kept_what_it_found((0.0, 0.1), (0.0, 1.0))
    assert kept_what_it_found((0.1, 0.1), (-1.0, 1.0))
    assert not kept_what_it_found((0.2, 0.1), (50.0, 1.0))
    assert not kept_what_it_found((-1.0, 0.1), (-50.0, 1.0))  # fewer collisions, less reward


def test_evaluations_round_trip_and_refuse_bad_input() -> None:
    e = _evaluation(2, np.arange(30) % 3, np.linspace(0, 1, 30))
    assert Evaluation.from_dict(json.loads(json.dumps(e.as_dict()))) == e
    with pytest.raises(ValueError, match="one length"):
        Evaluation(0, 0, (1, 2), (0.0,), (1.0, 2.0))
    with pytest.raises(ValueError, match="no evaluation"):
        select_best([])


# ---------------------------------------------------------------------- schedules
EPISODE_STEPS = 200


@pytest.mark.filterwarnings("ignore:Detected call of")
@pytest.mark.parametrize(("unit", "decay", "period", "lr_end"), [
    ("budget", 0.991, 7, 1e-4 * 0.991 ** (3746 // 7)),
    ("episode", 0.991**2, 1, 1e-4 * 0.991 ** (2 * 3746)),
    ("100-episodes", 0.991, 50, 1e-4 * 0.991 ** (3746 // 50)),
    ("none", 1.0, 1, 1e-4),
])
def test_the_learning_rate_decay_unit(unit: str, decay: float, period: int,
                                      lr_end: float) -> None:
    config = TrainConfig(steps=1_500_000, lr_decay_unit=unit)
    learner_config = method("qmix").config(**config.learner_overrides(EPISODE_STEPS))
    assert isinstance(learner_config, LearnerConfig)
    assert learner_config.lr_decay == pytest.approx(decay)
    assert learner_config.lr_decay_period == period
    updates = config.updates_budget(EPISODE_STEPS)
    assert updates == 7500 // 2 - 3  # one per 2 episodes once 8 are stored
    planned = schedule_after(learner_config, updates)
    assert planned["lr_end"] == pytest.approx(lr_end, rel=1e-9)
    assert planned["target_copies"] == updates // 100
    # The optimiser's rate after N scheduler steps is the one planned.
    learner = method("qmix").build(learner_config, SMALL, 0)
    assert isinstance(learner, Learner)
    for _ in range(300):
        learner.scheduler.step()
    lr_now = learner.optimizer.param_groups[0]["lr"]
    assert lr_now == pytest.approx(schedule_after(learner_config, 300)["lr_end"], rel=1e-9)


def test_the_unit_counts_the_recipes_factor_or_the_given_one() -> None:
    # qmix-original has no decay (factor 1) whatever the unit; given a factor, the unit counts it
    plain = TrainConfig(variant="qmix-original", lr_decay_unit="100-episodes")
    assert plain.learner_overrides(EPISODE_STEPS)["lr_decay"] == 1.0
    added = TrainConfig(variant="qmix-original", lr_decay_unit="episode",
                        learner={"lr_decay": 0.99})
    overrides = added.learner_overrides(EPISODE_STEPS)
    assert overrides["lr_decay"] == pytest.approx(0.99**2) and overrides["lr_decay_period"] == 1
    default = TrainConfig(variant="qmix-original", learner={"lr_decay": 0.991})
    assert default.lr_decay_unit == "100-episodes"
    assert default.learner_overrides(EPISODE_STEPS)["lr_decay_period"] == 50
    budget = TrainConfig(variant="qmix-original", lr_decay_unit="budget",
                         learner={"lr_decay": 0.991})
    assert budget.learner_overrides(EPISODE_STEPS)["lr_decay_period"] == 7
    assert TrainConfig(variant="mappo").lr_decay_unit == "budget"  # PPO: its linear decay


def test_a_decay_unit_is_refused_with_an_explicit_decay_or_for_ppo() -> None:
    with pytest.raises(ValueError, match="lr_decay_period"):
        TrainConfig(lr_decay_unit="100-episodes", learner={"lr_decay_period": 3})
    with pytest.raises(ValueError, match=r"100-episodes \(the default\).*--lr-decay-unit budget"):
        TrainConfig(learner={"lr_decay_period": 3})
    assert TrainConfig(lr_decay_unit="budget", learner={"lr_decay_period": 3})
    with pytest.raises(ValueError, match="lr_decay"):
        TrainConfig(lr_decay_unit="none", learner={"lr_decay": 0.9})
    with pytest.raises(ValueError, match="lr-decay-unit"):
        TrainConfig(variant="mappo", lr_decay_unit="episode")
    with pytest.raises(ValueError, match="lr-decay-unit"):
        TrainConfig(lr_decay_unit="weekly")
    with pytest.raises(ValueError, match="target_tau"):
        TrainConfig(learner={"target_tau": 1.5})


def _updates(learner: Learner, count: int) -> None:
    batch = random_batch(0)
    for _ in range(count):
        learner.update(batch)


def test_hard_target_copies_come_every_period_and_soft_updates_every_update() -> None:
    hard = Learner(LearnerConfig(target_update_period=3), SMALL, seed=0)
    copies = []
    original_sync = hard.sync_targets
    hard.sync_targets = lambda: (copies.append(hard.updates), original_sync())  # type: ignore[method-assign]
    _updates(hard, 10)
    assert copies == [3, 6, 9]
    assert schedule_after(hard.config, 10)["target_copies"] == 3
    # Soft: each update moves every target weight tau of the way to the online one.
    soft = Learner(LearnerConfig(target_tau=0.25), SMALL, seed=0)
    target_before = [p.detach().clone() for p in soft.target_agent.parameters()]
    _updates(soft, 1)
    for t_before, t_now, w in zip(target_before, soft.target_agent.parameters(),
                                  soft.agent.parameters(), strict=True):
        torch.testing.assert_close(t_now, t_before + 0.25 * (w - t_before))
    summary = schedule_after(soft.config, 10)
    assert summary["target_copies"] == 0 and summary["target_tau"] == 0.25
