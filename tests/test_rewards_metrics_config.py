"""Reward, metrics accumulator and config validation, without SUMO."""

from __future__ import annotations

import math

import pytest

from cav_core.rewards import RewardWeights, team_reward
from sim_bridge.config import EnvConfig, ScenarioConfig
from sim_bridge.metrics import EpisodeMetrics

W = RewardWeights()


def test_reward_hand_computation() -> None:
    # slot 0: 15 m/s -> +1; slot 1: 1 m/s -> -0.5 + 1/15; slot 2: 7.5 m/s collided -> 0.5 - 5;
    # slot 3 empty -> nothing
    reward = team_reward(
        [15.0, 1.0, 7.5, 9.0], [False, False, True, False], [True, True, True, False], W
    )
    assert reward == pytest.approx(1.0 + (-0.5 + 1 / 15) + (0.5 - 5.0))


def test_reward_threshold_is_strict_and_in_mps() -> None:
    assert team_reward([2.0], [False], [True], W) == pytest.approx(2.0 / 15)
    assert team_reward([1.999], [False], [True], W) == pytest.approx(1.999 / 15 - 0.5)


def test_reward_bounds_for_8_agents() -> None:
    best = team_reward([15.0] * 8, [False] * 8, [True] * 8, W)
    worst = team_reward([0.0] * 8, [True] * 8, [True] * 8, W)
    assert best == pytest.approx(8.0)
    assert worst == pytest.approx(-8 * 0.5 - 8 * 5.0)


def test_reward_rejects_ragged_inputs() -> None:
    with pytest.raises(ValueError):
        team_reward([1.0, 2.0], [False], [True, True], W)


def test_metrics_leave_out_empty_road_steps() -> None:
    m = EpisodeMetrics(step_length_s=0.1)
    m.add_step([10.0, 14.0], [1.0, 3.0], [10.0], [], crossed=1, reward=1.0)
    m.add_step([], [], [], [], crossed=0, reward=0.0)  # empty road
    m.add_step([6.0], [0.5], [6.0], [("a", "b")], crossed=1, reward=-4.0)
    m.time_loss_s.update({"a": 2.0, "c": 4.0})
    s = m.summary()
    assert s["avg_speed_mps"] == pytest.approx((12.0 + 6.0) / 2)
    assert s["avg_fuel_ml_s"] == pytest.approx((2.0 + 0.5) / 2)
    assert s["collisions"] == 1 and s["collided_vehicles"] == 2
    assert s["throughput_veh_h"] == pytest.approx(2 * 3600 / 0.3)
    assert s["mean_delay_s"] == pytest.approx(3.0)
    assert s["episode_reward"] == pytest.approx(-3.0)
    assert math.isnan(m.speed_series[1])


def test_defaults_are_the_papers_tables() -> None:
    cfg = EnvConfig()
    assert (cfg.step_length_s, cfg.episode_steps, cfg.n_agents) == (0.1, 200, 8)
    assert (cfg.alpha_low_speed, cfg.alpha_speed, cfg.alpha_collision) == (0.5, 1.0, 5.0)
    assert cfg.v_min_mps == 2.0 and cfg.collision_gap_m == 0.2
    sc = cfg.scenario
    assert (sc.arm_length_m, sc.lane_width_m, sc.speed_limit_mps, sc.vehicle_length_m) == (
        100.0, 3.2, 15.0, 5.0,
    )
    assert (sc.idm_desired_speed_mps, sc.idm_time_gap_s, sc.idm_min_gap_m, sc.idm_delta) == (
        15.0, 1.0, 5.0, 4.0,
    )


def test_unknown_config_name_raises_naming_it() -> None:
    with pytest.raises(ValueError, match="densty"):
        EnvConfig.from_kwargs(densty=150)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("density", -1.0),
        ("junction_type", "roundabout"),
        ("episode_steps", 0),
        ("step_length_s", math.nan),
        ("n_agents", 4),
        ("cav_driver", "human"),
        ("lane_width_m", 0.0),
    ],
)
def test_bad_config_value_raises_naming_it(name: str, value: object) -> None:
    expected = "density_veh_h_lane" if name == "density" else name
    with pytest.raises(ValueError, match=expected):
        EnvConfig.from_kwargs(**{name: value})


def test_scenario_digest_changes_with_fields() -> None:
    assert ScenarioConfig().digest() == ScenarioConfig().digest()
    assert ScenarioConfig().digest() != ScenarioConfig(density_veh_h_lane=300).digest()
