"""The junction's speed limits hold for the slot vehicles over real libsumo (rule 6 of
:mod:`cav_core.masks`).

Under speed mode 0 SUMO no longer keeps a policy-driven vehicle under the speed of the lane it is
on, so the mask must: the greedy ``accelerate`` policy (the strongest available acceleration on
every step, the hardest driver for the rule) runs seeded episodes of the default scenario with
the shield on and off, and on every step every slot vehicle on one of the junction's internal
lanes (id ``:...``) must be at most at that lane's speed. The left turners must still have driven
close to their 9.26 m/s there (the rule must not be so cautious that it makes the check vacuous).
"""

from __future__ import annotations

import libsumo
import numpy as np
import pytest

from cav_core.layout import SLOTS
from msgs_schema.actions import ACCELERATIONS_MPS2

pytestmark = pytest.mark.sumo
LEFT_MPS = 9.26
"""SUMO's speed on the left turns' internal lanes in the default network."""
TOLERANCE_MPS = 1e-6


def strongest_available(mask: np.ndarray) -> int:
    """The ``accelerate`` policy: the available action with the largest acceleration."""
    return int(max(np.flatnonzero(mask), key=lambda i: ACCELERATIONS_MPS2[i]))


@pytest.mark.parametrize("shield", [True, False], ids=["shield", "no-shield"])
def test_slot_vehicles_keep_the_internal_lanes_speed_limits(make_pymarl_env, shield) -> None:
    env = make_pymarl_env(density=150, episode_steps=300,
                          road_side="zones" if shield else "none")
    limits = env.spec.junction_speed_mps
    assert len(limits) == env.n_agents
    for slot, info in enumerate(SLOTS):
        expected = LEFT_MPS if info.movement == "left" else env.spec.v_max_mps
        assert limits[slot] == expected, (slot, limits)
    peak_left = 0.0
    internal_steps = 0
    for seed in (0, 1):
        env.reset(seed=seed)
        done = False
        while not done:
            actions = [strongest_available(m) for m in env.get_avail_actions()]
            _, terminated, info = env.step(actions)
            done = terminated or info["truncated"]
            for slot, vid in enumerate(env.holders):
                if vid is None:
                    continue
                lane = libsumo.vehicle.getLaneID(vid)
                if not lane.startswith(":"):
                    continue
                internal_steps += 1
                speed = libsumo.vehicle.getSpeed(vid)
                lane_limit = libsumo.lane.getMaxSpeed(lane)
                assert lane_limit >= limits[slot], (slot, lane, lane_limit)
                assert speed <= lane_limit + TOLERANCE_MPS, (
                    f"seed {seed} step {env.steps}: slot {slot} ({vid}) at {speed} m/s on {lane} "
                    f"(limit {lane_limit} m/s)"
                )
                if SLOTS[slot].movement == "left":
                    peak_left = max(peak_left, speed)
    assert internal_steps > 100
    assert peak_left > 0.9 * LEFT_MPS, f"left turners peaked at {peak_left} m/s in the junction"
