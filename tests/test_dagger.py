"""DAgger (training/dagger.py): the teacher labels the states the network reaches without
changing them, a rule keeping a history labels its own episode exactly, the rounds pull the
network's own decisions to the teacher's, and ``cav-train --dagger`` records every round."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cav_core.seeds import TRAINING
from cav_nodes.agent_net import AgentNetConfig
from cav_nodes.policies import NetworkTeam, TeamPolicy
from msgs_schema.actions import ACCELERATIONS_MPS2
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from training.config import TrainConfig
from training.dagger import (
    Labelled,
    agreement_of,
    dagger,
    dagger_seed,
    demonstrated,
    missed_brakes,
    rollouts,
)
from training.imitate import demonstrations
from training.learner import Learner, LearnerConfig
from training.rollout import collect_episode, collect_labelled_episode

pytestmark = pytest.mark.sumo

NO_ROAD_SIDE = {"road_side": "none", "obs": "v2v", "reward": "team", "alpha_collision": 200.0}


def test_dagger_seeds_are_training_seeds_of_their_own() -> None:
    seeds = {dagger_seed(0, r, k) for r in range(3) for k in range(50)}
    assert len(seeds) == 150 and all(TRAINING.first <= s < TRAINING.first + TRAINING.size
                                     for s in seeds)
    assert dagger_seed(1, 0, 0) != dagger_seed(0, 0, 0)
    with pytest.raises(ValueError, match=">= 0"):
        dagger_seed(0, -1, 0)


def test_the_teacher_labels_without_changing_the_episode_and_keeps_its_history() -> None:
    """``accelerate`` drives 150 steps after a 100-step warm-up with ``v2v-fcfs`` as the teacher:
    the episode is the one ``accelerate`` drives alone, every label is an action the mask
    allowed, and the rule disagrees somewhere (it yields). ``v2v-fcfs`` labelling its own
    episode (a second copy, shown the same states from the warm-up on) answers exactly what it
    did: its history is the episode's."""
    config = EnvConfig.from_kwargs(density=300, warmup_steps=100, warmup_driver="policy",
                                   episode_steps=150, **NO_ROAD_SIDE)
    env = IntersectionEnv(config)
    try:
        alone = collect_episode(env, TeamPolicy.build("accelerate"), 41)
        teacher = TeamPolicy.build("v2v-fcfs", spec=env.spec)
        taught, labels = collect_labelled_episode(env, TeamPolicy.build("accelerate"),
                                                  teacher, 41)
        assert labels is not None and labels.shape == taught.actions.shape
        assert np.array_equal(taught.actions, alone.actions)
        assert np.array_equal(taught.obs, alone.obs)
        occupied = labels >= 0
        assert np.array_equal(occupied, taught.actions >= 0)
        steps, slots = np.nonzero(occupied)
        assert all(taught.avail[t, s, labels[t, s]] == 1 for t, s in zip(steps, slots,
                                                                          strict=True))
        assert (labels[occupied] != taught.actions[occupied]).any()

        own, own_labels = collect_labelled_episode(
            env, TeamPolicy.build("v2v-fcfs", spec=env.spec),
            TeamPolicy.build("v2v-fcfs", spec=env.spec), 41)
        assert own_labels is not None and np.array_equal(own_labels, own.actions)
    finally:
        env.close()


def test_rounds_pull_the_networks_own_decisions_to_the_teacher() -> None:
    """From an untrained network and 2 demonstrations of ``accelerate``, 2 rounds of 4 rollouts
    and 120 fit steps: the rollouts are the network's own (greedy, so the first set disagrees
    with the teacher often), and after the rounds it does what the teacher would in at least
    97 % of its own decisions."""
    config = EnvConfig.from_kwargs(density=150, episode_steps=120, reward="team")
    env = IntersectionEnv(config)
    spec = env.spec
    env.close()
    learner = Learner(LearnerConfig(), AgentNetConfig(obs_dim=spec.obs_dim), seed=0)
    base = demonstrations("accelerate", config, [TRAINING.first + 11, TRAINING.first + 12])
    first = rollouts(learner, "accelerate", config, [TRAINING.first + 13])
    env = IntersectionEnv(config)
    try:
        greedy = collect_episode(env, NetworkTeam(learner.agent), TRAINING.first + 13)
    finally:
        env.close()
    assert np.array_equal(first[0].episode.actions, greedy.actions)
    rounds = dagger(learner, "accelerate", config, spec, run_seed=0, base=base, rounds=2,
                    episodes=4, updates=120)
    assert [r.round for r in rounds] == [0, 1, 2]
    assert rounds[0].agreement < 0.9
    assert rounds[-1].agreement >= 0.97 > rounds[0].agreement
    assert rounds[-1].td_loss is None and all(np.isfinite(r.td_loss) for r in rounds[:-1])
    assert agreement_of(demonstrated(base)) == 1.0
    assert missed_brakes(demonstrated(base)) == 0.0
    # a teacher that always brakes hardest: every decision that did not brake missed one
    occupied = base[0].actions >= 0
    braking = Labelled(base[0], np.where(occupied, 6, -1))
    did_not = np.asarray(ACCELERATIONS_MPS2)[base[0].actions[occupied]] >= 0
    assert missed_brakes([braking]) == pytest.approx(did_not.mean()) and did_not.any()
    assert all(0.0 <= r.missed_brakes <= 1.0 for r in rounds)


def test_dagger_needs_a_start_and_a_rule() -> None:
    with pytest.raises(ValueError, match="--init-from or --init-bags"):
        TrainConfig(dagger="v2v-fcfs")
    with pytest.raises(ValueError, match="--dagger 'ppo'"):
        TrainConfig(init_from="accelerate", dagger="ppo")
    with pytest.raises(ValueError, match="--dagger-rounds 0"):
        TrainConfig(init_from="accelerate", dagger="accelerate", dagger_rounds=0)


def test_cav_train_dagger_records_every_round(tmp_path) -> None:
    from training.train import main as train_main

    out = tmp_path / "run"
    args = ["--steps", "400", "--workers", "1", "--batch-size", "2", "--eval-every", "0",
            "--eval-episodes", "1",
            "--confirm-episodes", "2", "--init-from", "v2v-fcfs", "--init-episodes", "2",
            "--init-updates", "3", "--dagger", "v2v-fcfs", "--dagger-rounds", "2",
            "--dagger-episodes", "2", "--density", "150", "--out", str(out)]
    for name, value in NO_ROAD_SIDE.items():
        args += ["--set", f"{name}={value}"]
    assert train_main(args) == 0
    init = json.loads((out / "init.json").read_text())
    record = init["dagger"]
    assert record["teacher"] == "v2v-fcfs" and record["episodes_per_round"] == 2
    assert [r["round"] for r in record["rounds"]] == [0, 1, 2]
    assert all(0.0 <= r["agreement"] <= 1.0 and len(r["seeds"]) == 2 for r in record["rounds"])
    assert not set(init["fit_seeds"]) & {s for r in record["rounds"] for s in r["seeds"]}
