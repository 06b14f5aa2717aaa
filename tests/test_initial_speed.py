"""``initial_speed=random``: the vehicles present at time 0 start at seeded random speeds within
the paper's range; ``rest`` (the default) leaves them at rest."""

from __future__ import annotations

import numpy as np
import pytest

from cav_core.initial import initial_speed
from msgs_schema.actions import NOOP_ACTION
from sim_bridge.config import EnvConfig
from sim_bridge.scenario import INITIAL_VEHICLE_PREFIX

LOW, HIGH = 2.0, 15.0


def test_draw_is_a_function_of_seed_and_vehicle_within_range() -> None:
    ids = [f"{INITIAL_VEHICLE_PREFIX}{slot}_0" for slot in range(8)]
    draws = np.array([[initial_speed(seed, vid, LOW, HIGH) for vid in ids]
                      for seed in range(200)])
    assert draws.min() >= LOW and draws.max() < HIGH
    # reproducible, and neither constant across seeds nor across vehicles
    assert initial_speed(7, ids[3], LOW, HIGH) == draws[7, 3]
    assert len(np.unique(draws[:, 0])) == 200 and len(np.unique(draws[0])) == 8
    # about uniform: 1,600 draws, mean within 4 standard errors of the middle
    sd = (HIGH - LOW) / np.sqrt(12.0)
    assert abs(draws.mean() - (LOW + HIGH) / 2) < 4 * sd / np.sqrt(draws.size)
    with pytest.raises(ValueError, match="initial speed range"):
        initial_speed(0, ids[0], 5.0, 2.0)


def test_bad_value_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="initial_speed"):
        EnvConfig.from_kwargs(initial_speed="fast")


def _start_speeds(env, seed: int) -> dict[str, float]:
    import libsumo

    env.reset(seed=seed)
    return {vid: libsumo.vehicle.getSpeed(vid) for vid in libsumo.vehicle.getIDList()
            if vid.startswith(INITIAL_VEHICLE_PREFIX)}


def test_episode_starts_from_the_drawn_speeds(make_pymarl_env) -> None:
    import libsumo

    env = make_pymarl_env(road_side="none", initial_speed="random")
    speeds = _start_speeds(env, 11)
    assert len(speeds) == 8
    for vid, v in speeds.items():
        assert v == pytest.approx(initial_speed(11, vid, LOW, HIGH), abs=1e-9)
        assert env._sim.speed(vid) == v  # what the first observation reads
    obs_first = [o.copy() for o in env.get_obs()]
    # The next step starts from the drawn speed: one step changes it by at most 3.5 m/s^2 x 0.1 s,
    # and the distance driven is the ballistic one from it (a vehicle left at rest would be
    # below 0.35 m/s).
    before = {vid: libsumo.vehicle.getLanePosition(vid) for vid in speeds}
    avail = env.get_avail_actions()
    env.step([NOOP_ACTION if row[NOOP_ACTION] else int(np.flatnonzero(row)[0])
              for row in avail])
    for vid, v in speeds.items():
        if vid in libsumo.vehicle.getIDList() and libsumo.vehicle.getRoadID(vid).endswith("_in"):
            after = libsumo.vehicle.getSpeed(vid)
            assert abs(after - v) <= 0.35 + 1e-6, vid
            moved = libsumo.vehicle.getLanePosition(vid) - before[vid]
            assert moved == pytest.approx((v + after) / 2 * 0.1, abs=1e-6), vid
    # Same seed, same start; another seed, other speeds.
    assert _start_speeds(env, 11) == speeds
    assert all(np.array_equal(a, b) for a, b in zip(env.get_obs(), obs_first, strict=True))
    assert _start_speeds(env, 12) != speeds


def test_rest_is_the_default_and_starts_at_rest(make_pymarl_env) -> None:
    assert EnvConfig().initial_speed == "rest"
    env = make_pymarl_env(road_side="none")
    assert set(_start_speeds(env, 11).values()) == {0.0}
