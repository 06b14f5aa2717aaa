"""Learned coordination's pieces: the team reward over every vehicle, the rules that read the V2X
state (``glide``, ``yield``), the start from a rule (``--init-from``), ``--policy default`` by
density, the coordination report and ``cav-compare --verdict``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cav_core.fallback import fallback_action
from cav_core.rewards import RewardWeights, road_reward
from cav_core.spec import CavSpec
from cav_nodes.policies import TeamPolicy, policy_needs
from cav_nodes.rules import GlidePolicy, YieldPolicy, action_towards
from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS, NOOP_ACTION
from sim_bridge.config import EnvConfig

W = RewardWeights()


def test_road_reward_hand_computation() -> None:
    # 4 vehicles: 15 m/s (+1), 0 m/s (-0.5), 7.5 m/s (+0.5), 1.5 m/s (0.1 - 0.5); one collided.
    speeds = [15.0, 0.0, 7.5, 1.5]
    expected = 8 * (1.0 - 0.5 + 0.5 + 0.1 - 0.5) / 4 - 5.0
    assert road_reward(speeds, 1, 8, W) == pytest.approx(expected)


def test_road_reward_is_a_mean_not_a_sum() -> None:
    """Twice the traffic at the same speeds scores the same: the scale does not grow with the
    number of vehicles on the road, and an empty road scores only its collisions."""
    assert road_reward([9.0, 3.0] * 10, 0, 8, W) == pytest.approx(road_reward([9.0, 3.0], 0, 8, W))
    assert road_reward([], 0, 8, W) == 0.0
    assert road_reward([], 2, 8, W) == pytest.approx(-10.0)
    assert road_reward([15.0] * 30, 0, 8, W) == pytest.approx(8.0)  # the paper's best step
    with pytest.raises(ValueError):
        road_reward([1.0], -1, 8, W)


def test_reward_choice_is_validated() -> None:
    assert EnvConfig().reward == "paper"
    assert EnvConfig.from_kwargs(reward="team").reward == "team"
    with pytest.raises(ValueError, match="reward"):
        EnvConfig.from_kwargs(reward="speed")


@pytest.mark.sumo
def test_team_reward_sums_to_the_reported_average_speed(make_pymarl_env) -> None:
    """Without the low-speed term and collisions, an episode's team reward is exactly
    ``N * alpha2 / v_max`` times the sum of the per-step mean speeds of all vehicles, which is the
    reported average speed times the steps: the reward ranks episodes as the metric does."""
    env = make_pymarl_env(density=300, warmup_steps=100, reward="team", alpha_low_speed=0.0,
                          episode_steps=60)
    env.reset(seed=7)
    total, done = 0.0, False
    while not done:
        masks = env.get_avail_actions()
        actions = [max(np.flatnonzero(m), key=lambda i: ACCELERATIONS_MPS2[i]) for m in masks]
        reward, terminated, info = env.step(actions)
        assert info["collisions"] == 0
        if not info["warmup"]:  # the warm-up is driven, not scored
            total += reward
        done = terminated or info["truncated"]
    record = info["episode"]
    speeds = np.asarray(env.metrics.speed_series)
    assert not np.isnan(speeds).any()
    assert total == pytest.approx(8 * speeds.sum() / 15.0, rel=1e-9)
    assert total == pytest.approx(8 * record["avg_speed_mps"] * record["steps"] / 15.0, rel=1e-9)
    assert record["episode_reward"] == pytest.approx(total)


# ------------------------------------------------------------------ rules
def _v2x_spec() -> CavSpec:
    return CavSpec(junction_entry_m=20.0, **CavSpec.layout_fields("v2x"))


def _obs(spec: CavSpec, **values: float) -> np.ndarray:
    index = {name: i for i, name in enumerate(spec.obs_fields)}
    obs = np.zeros(spec.obs_dim, dtype=np.float32)
    obs[index["occupied"]] = 1.0
    obs[index["obstacle_gap"]] = 1.0
    obs[index["dist_to_entry"]] = 0.5
    for name, value in values.items():
        obs[index[name]] = value
    return obs


ALL = np.ones(N_ACTIONS, dtype=np.int8)


def test_glide_accelerates_when_nothing_holds_it() -> None:
    spec = _v2x_spec()
    rule = GlidePolicy(0, spec)
    strongest = int(np.argmax(ACCELERATIONS_MPS2))
    assert rule.act(_obs(spec, speed=0.5, v2i_granted=1.0), ALL, "cav") == strongest
    assert rule.act(_obs(spec, speed=0.5), ALL, "cav") == strongest  # no wait announced
    assert rule.act(_obs(spec), ALL, None) == NOOP_ACTION


def test_glide_aims_to_arrive_as_the_zone_clears() -> None:
    """Held 42 m short of its obstacle with 4 s announced: its target is (42 - 2) / 4 = 10 m/s,
    so at 12 m/s it brakes towards 10, at 6 m/s it speeds up, at 10 m/s it keeps the speed."""
    spec = _v2x_spec()
    rule = GlidePolicy(0, spec)
    held = {"obstacle_gap": 0.42, "v2i_zone_wait": 0.4}
    for speed, sign in ((12.0, -1), (6.0, 1), (10.0, 0)):
        action = rule.act(_obs(spec, speed=speed / 15.0, **held), ALL, "cav")
        assert np.sign(ACCELERATIONS_MPS2[action]) == sign
        assert action == action_towards(speed, 10.0, ALL, spec)


def test_rules_keep_to_the_mask() -> None:
    spec = _v2x_spec()
    rng = np.random.default_rng(0)
    for rule in (GlidePolicy(3, spec), YieldPolicy(3, spec)):
        for _ in range(500):
            obs = rng.uniform(0.0, 1.0, spec.obs_dim).astype(np.float32)
            mask = (rng.uniform(size=N_ACTIONS) < 0.5).astype(np.int8)
            mask[rng.integers(N_ACTIONS)] = 1
            assert mask[rule.act(obs, mask, "cav")] == 1


def test_yield_does_not_accelerate_while_a_conflicting_vehicle_is_inside() -> None:
    spec = _v2x_spec()
    index = {name: i for i, name in enumerate(spec.obs_fields)}
    rule = YieldPolicy(0, spec)
    free = _obs(spec, speed=0.3, v2i_granted=1.0)
    assert ACCELERATIONS_MPS2[rule.act(free, ALL, "cav")] > 0
    # Slot 0 (the layout's rule) conflicts with slot 0 + k for some k: make that peer inside.
    from cav_core.shield import CONFLICTS

    k = next(k for k in range(1, 8) if k % 8 in CONFLICTS[0])
    base = index[f"v2v_{k}_present"]
    busy = free.copy()
    busy[base] = 1.0
    busy[index[f"v2v_{k}_inside"]] = 1.0
    assert rule.act(busy, ALL, "cav") == fallback_action(ALL) == NOOP_ACTION


def test_rules_need_the_v2x_observation() -> None:
    assert policy_needs("glide").scenario_overrides == {"obs": "v2x"}
    with pytest.raises(ValueError, match="v2x"):
        GlidePolicy(0, CavSpec(junction_entry_m=20.0))
    with pytest.raises(ValueError, match="spec"):
        TeamPolicy.build("yield")


# ------------------------------------------------------------------ the start from a rule
def test_clone_seeds_are_training_seeds_apart_from_the_runs_own() -> None:
    from cav_core.seeds import TRAINING, training_seed
    from training.imitate import clone_seed

    seeds = [clone_seed(0, k) for k in range(200)]
    assert all(TRAINING.contains(s) for s in seeds) and len(set(seeds)) == 200
    assert not set(seeds) & {training_seed(0, k) for k in range(20_000)}
    assert clone_seed(1, 0) != clone_seed(0, 0)


@pytest.mark.sumo
def test_cloned_network_takes_the_rules_actions_on_held_out_episodes() -> None:
    """After the fit (8 demonstration episodes, 150 steps), the agent network's masked greedy
    choice is ``accelerate``'s in at least 99 % of the decisions of 8 episodes it never saw."""
    from cav_nodes.agent_net import AgentNetConfig
    from sim_bridge.env import IntersectionEnv
    from training.imitate import agreement, demonstrations, start_from_rule
    from training.learner import Learner, LearnerConfig

    config = EnvConfig.from_kwargs(density=150, reward="team")
    env = IntersectionEnv(config)
    spec = env.spec
    env.close()
    learner = Learner(LearnerConfig(), AgentNetConfig(obs_dim=spec.obs_dim), seed=0)
    held_out = demonstrations("accelerate", config, list(range(900, 904)))  # development seeds
    before = agreement(learner, held_out, spec)
    report, fitted = start_from_rule(learner, "accelerate", config, spec, run_seed=0,
                                     episodes=8, updates=150)
    assert [e.seed for e in fitted] == report.fit_seeds
    assert not set(report.fit_seeds) & set(report.check_seeds)
    assert report.agreement_check >= 0.99
    assert agreement(learner, held_out, spec) >= 0.99 > before
    # The mixer was fitted too (its TD loss is finite) and the targets equal the online nets.
    assert np.isfinite(report.td_loss)
    for a, b in zip(learner.agent.state_dict().values(),
                    learner.target_agent.state_dict().values(), strict=True):
        assert torch.equal(a, b)


@pytest.mark.sumo
def test_cav_train_init_from_records_the_start_and_resumes_without_refitting(tmp_path) -> None:
    from training.train import main as train_main

    out = tmp_path / "run"
    args = ["--steps", "800", "--workers", "1", "--batch-size", "2", "--eval-every", "0",
            "--eval-episodes", "1", "--confirm-episodes", "2",
            "--init-from", "accelerate", "--init-episodes", "2",
            "--init-updates", "3", "--set", "reward=team", "--out", str(out)]
    assert train_main(args) == 0
    init = json.loads((out / "init.json").read_text())
    assert init["rule"] == "accelerate" and init["updates"] == 3 and len(init["fit_seeds"]) == 2
    assert (out / "checkpoints" / "init" / "model.safetensors").exists()
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["init_from"] == "accelerate" and config["env"]["reward"] == "team"
    stamp = (out / "init.json").stat().st_mtime_ns
    assert train_main(["--resume", str(out)]) == 0
    assert (out / "init.json").stat().st_mtime_ns == stamp


def test_init_from_is_refused_where_it_does_not_apply() -> None:
    from training.config import TrainConfig

    with pytest.raises(ValueError, match="init-from"):
        TrainConfig(init_from="overpass")
    with pytest.raises(ValueError, match="on policy"):
        TrainConfig(variant="mappo", init_from="accelerate")


def test_default_policy_is_the_one_of_the_nearest_density(tmp_path, monkeypatch) -> None:
    from cav_nodes import policies

    for name in ("p150", "p300"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "meta.json").write_text("{}")
    (tmp_path / "defaults.json").write_text(json.dumps({"150": "p150", "300": "p300"}))
    monkeypatch.setattr(policies, "POLICIES_DIR", tmp_path)
    monkeypatch.setattr(policies, "DEFAULTS_FILE", tmp_path / "defaults.json")
    pick = {d: policies.resolve_policy("default", d) for d in (0, 150, 200, 225, 260, 300, 900)}
    assert pick == {0: str(tmp_path / "p150"), 150: str(tmp_path / "p150"),
                    200: str(tmp_path / "p150"), 225: str(tmp_path / "p150"),
                    260: str(tmp_path / "p300"), 300: str(tmp_path / "p300"),
                    900: str(tmp_path / "p300")}
    assert policies.resolve_policy("default") == str(tmp_path / "p150")
    assert policies.resolve_policy("accelerate", 300) == "accelerate"
    (tmp_path / "defaults.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"defaults\.json"):
        policies.resolve_policy("default", 300)


def test_shipped_defaults_name_shipped_checkpoints() -> None:
    from cav_nodes.policies import default_policies

    table = default_policies()
    assert 150.0 in table
    for folder in table.values():
        assert (folder / "meta.json").is_file() and (folder / "model.safetensors").is_file()


# ------------------------------------------------------------------ the across-seed report
def _cell(speeds: list[float], delays: list[float], collisions: float = 0.0) -> dict:
    from experiments.compare import summarise

    episodes = [{"seed": 2_000_000 + k, "avg_speed_mps": v, "mean_delay_s": d,
                 "collisions": collisions}
                for k, (v, d) in enumerate(zip(speeds, delays, strict=True))]
    return {**summarise(episodes), "episodes": episodes}


def test_coordination_report_judges_the_bars_per_density() -> None:
    from experiments.coordination import summarise_group

    base = [8.0, 7.0, 9.0, 8.5]
    delay = [10.0, 11.0, 9.0, 10.0]
    cells = {"accelerate": _cell(base, delay), "sumo": _cell([5.0] * 4, [15.0] * 4),
             "glide": _cell([v - 0.2 for v in base], delay),
             "qmix s0": _cell([v * 1.12 for v in base], [d - 1 for d in delay]),
             "qmix s1": _cell([v * 1.02 for v in base], delay),
             "qmix s2": _cell([v - 0.5 for v in base], delay)}
    at300 = summarise_group({"density": 300, "protocol": "warm", "cells": cells}, "qmix", 0)
    assert at300["best_rule"] == "accelerate" and list(at300["seeds"]) == [0, 1, 2]
    assert at300["seeds"][0]["ratio_to_best_rule"] == pytest.approx(1.12)
    assert at300["bars"]["speed"]["met"] and at300["bars"]["delay"]["met"]
    assert not at300["bars"]["every_seed_at_least_accelerate"]["met"]  # seed 2 is 0.5 below
    assert at300["across_seeds"]["n"] == 3
    assert at300["across_seeds"]["mean"] == pytest.approx(
        np.mean([np.mean(base) * 1.12, np.mean(base) * 1.02, np.mean(base) - 0.5]))
    shipped1 = summarise_group({"density": 300, "protocol": "warm", "cells": cells}, "qmix", 1)
    assert not shipped1["bars"]["speed"]["met"]  # 2 % is not 10 %
    at150 = summarise_group({"density": 150, "protocol": "warm", "cells": cells}, "qmix", 1)
    assert at150["bars"]["speed"]["met"] and at150["bars"]["delay"]["met"]
    crashed = dict(cells, **{"qmix s1": _cell(base, delay, collisions=1.0)})
    assert not summarise_group({"density": 150, "protocol": "warm", "cells": crashed}, "qmix",
                               1)["bars"]["collision_free"]["met"]
    with pytest.raises(ValueError, match="no 'ppo s<K>' rows"):
        summarise_group({"density": 150, "protocol": "warm", "cells": cells}, "ppo", None)


def test_verdict_says_who_wins_by_the_paired_ci() -> None:
    from experiments.compare import compare_cells, verdict

    base = [8.0, 7.0, 9.0, 8.5] * 10
    delay = [10.0] * 40
    cells = {"accelerate": _cell(base, delay), "sumo": _cell([5.0] * 40, delay),
             "overpass": _cell([12.0] * 40, delay),
             "fast": _cell([v + 0.5 for v in base], delay),
             "same": _cell([v + (0.01 if k % 2 else -0.01) for k, v in enumerate(base)], delay),
             "slow": _cell([v - 0.5 for v in base[:4]] * 10, delay)}
    compare_cells(cells)
    group = {"density": 300, "protocol": "warm", "cells": cells}
    assert "faster than the best rule, accelerate" in verdict(group, "fast")
    assert "no difference from the best rule" in verdict(group, "same")
    assert "slower than the best rule" in verdict(group, "slow")
    assert "the limit 12.00" in verdict(group, "fast")
    assert verdict(group, "accelerate").endswith("it is the best rule")
    short = {"density": 150, "protocol": "warm", "cells": {
        "accelerate": _cell(base[:3], delay[:3]), "ros": _cell(base[:3], delay[:3])}}
    compare_cells(short["cells"])
    assert "a demonstration, not a result" in verdict(short, "ros")
    with pytest.raises(ValueError, match="no row"):
        verdict(group, "nobody")
