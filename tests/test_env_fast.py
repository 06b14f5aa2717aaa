"""The environment's per-step fast paths against the obviously-correct slow ones, bit for bit.

- :class:`cav_core.observe.SlotObserver` (memoised, constants hoisted) must give exactly what
  :func:`cav_core.observe.observe` gives, the function the CAV nodes and the bag reader call;
- :class:`cav_core.masks.MaskTable` exactly what :func:`cav_core.masks.mask_row` gives;
- over whole SUMO episodes, every observation, mask, reading, gap and the per-step metrics must
  equal what the reference path computes from SUMO's own getters (no subscription involved).
"""

from __future__ import annotations

import math
import struct

import libsumo
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cav_core.fallback import fallback_action
from cav_core.layout import ARM_DIRECTIONS, OUT_EDGES, SLOTS
from cav_core.masks import MaskTable, mask_row
from cav_core.observe import (
    SlotObserver,
    heading_from_sumo_angle,
    observe,
    stop_line_distance_m,
    sumo_angle_quaternion,
    yaw_quaternion,
)
from cav_core.spec import CavSpec
from msgs_schema.actions import ACCELERATIONS_MPS2
from msgs_schema.records import OdomReading

LIMITS = (15.0, 9.26) * 4
"""The default scenario's junction limits (left turns 9.26 m/s on their internal lanes)."""
SPECS = [
    CavSpec(junction_entry_m=10.4),
    CavSpec(junction_entry_m=10.4, stop_margin_m=None),
    CavSpec(junction_entry_m=10.4, junction_speed_mps=LIMITS),
    CavSpec(junction_entry_m=10.4, stop_margin_m=None, junction_speed_mps=LIMITS),
]
coords = st.one_of(
    st.floats(-120.0, 120.0, allow_nan=False),
    st.sampled_from([0.0, -0.0, 10.4, -10.4, 100.0]),
)
speeds = st.one_of(
    st.floats(0.0, 15.0, allow_nan=False), st.sampled_from([0.0, -0.0, 15.0, 14.999999999])
)
gaps = st.one_of(
    st.floats(0.0, 200.0, allow_nan=False),
    st.floats(0.0, 200.0, allow_nan=False, width=32),  # already float32, as front_gap carries
    st.sampled_from([math.inf, 0.0, -0.0, 5.0, 1.0, 100.0]),
)
angles = st.one_of(
    st.floats(-360.0, 720.0, allow_nan=False), st.sampled_from([0.0, 90.0, 180.0, 270.0])
)
near_line = st.tuples(
    st.sampled_from([1, 3, 5, 7, 0, 2]),  # mostly left turns
    st.one_of(st.floats(-25.0, 40.0, allow_nan=False), st.sampled_from([0.0, -0.0, 1e-12])),
    st.floats(-6.0, 6.0, allow_nan=False),
)
"""``(slot, d, lateral)``: a front bumper ``d`` before the slot's stop line along its arm's axis
(negative: inside the junction), ``lateral`` beside the axis."""


def position(slot: int, to_line: float, lateral: float) -> tuple[float, float]:
    """``(x, y)`` of a front bumper ``to_line`` before ``slot``'s stop line (entry 10.4 m)."""
    dx, dy = ARM_DIRECTIONS[SLOTS[slot].arm]
    along = 10.4 + to_line
    return along * dx - lateral * dy, along * dy + lateral * dx


def bits(values: tuple[float, ...]) -> bytes:
    return struct.pack(f"{len(values)}d", *values)


@settings(max_examples=400, deadline=None)
@given(
    st.integers(0, len(SPECS) - 1),
    st.lists(st.tuples(st.integers(0, 7), coords, coords, angles, speeds, gaps), min_size=1,
             max_size=6),
)
def test_slot_observer_is_observe_bit_for_bit(spec_index, calls) -> None:
    spec = SPECS[spec_index]
    fast = SlotObserver(spec)
    for _ in range(2):  # the second round hits the memo
        for slot, x, y, angle, speed, gap in calls:
            qz, qw = sumo_angle_quaternion(angle)
            assert bits((qz, qw)) == bits(yaw_quaternion(heading_from_sumo_angle(angle)))
            expected = observe(spec, slot, OdomReading(0, "v", x, y, qz, qw, speed), gap)
            got = fast.observe(slot, x, y, qz, qw, speed, gap)
            assert bits(got[0]) == bits(expected[0])
            assert got[1] == expected[1]
            slow_line = stop_line_distance_m(slot, x, y, spec.junction_entry_m)
            assert bits((fast.stop_line_distance_m(slot, x, y),)) == bits((slow_line,))
            as_f32 = np.float32(got[0]).tobytes()
            assert as_f32 == np.float32(expected[0]).tobytes()


@settings(max_examples=400, deadline=None)
@given(
    st.integers(0, len(SPECS) - 1),
    st.lists(st.tuples(near_line, angles, speeds, gaps), min_size=1, max_size=6),
)
def test_slot_observer_is_observe_near_and_inside_the_junction(spec_index, calls) -> None:
    """The same equivalence where rule 6 of the mask binds: left turners (and throughs beside
    them) within 40 m of their stop line and inside the junction, at any speed."""
    spec = SPECS[spec_index]
    fast = SlotObserver(spec)
    for _ in range(2):
        for (slot, to_line, lateral), angle, speed, gap in calls:
            x, y = position(slot, to_line, lateral)
            qz, qw = sumo_angle_quaternion(angle)
            expected = observe(spec, slot, OdomReading(0, "v", x, y, qz, qw, speed), gap)
            got = fast.observe(slot, x, y, qz, qw, speed, gap)
            assert bits(got[0]) == bits(expected[0])
            assert got[1] == expected[1]


def test_slot_observer_masks_differ_where_the_limit_binds() -> None:
    """The near-line equivalence is not vacuous: with the limits, a left turner at 14 m/s 10 m
    before its line (and at 12 m/s inside) has a different mask than without them, and the
    observer gives it."""
    plain, limited = SlotObserver(SPECS[0]), SlotObserver(SPECS[2])
    for to_line, speed in ((10.0, 14.0), (-3.0, 12.0)):
        x, y = position(1, to_line, 1.6)
        with_limit = limited.observe(1, x, y, 0.0, 1.0, speed, math.inf)[1]
        assert with_limit != plain.observe(1, x, y, 0.0, 1.0, speed, math.inf)[1]
        assert with_limit == observe(SPECS[2], 1, OdomReading(0, "v", x, y, 0.0, 1.0, speed),
                                     math.inf)[1]


bounds = st.one_of(st.none(), st.floats(-2.0, 16.0, allow_nan=False),
                   st.sampled_from([9.26, 15.0, -1.75]))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 1), st.lists(st.tuples(speeds, gaps, bounds), min_size=1, max_size=8))
def test_mask_table_is_mask_row(spec_index, triples) -> None:
    spec = SPECS[spec_index]
    args = (spec.step_length_s, spec.v_max_mps, spec.mask_min_gap_m, spec.stop_margin_m)
    table = MaskTable(*args, max_size=3)  # small: the clearing path runs too
    for speed, gap, bound in triples + triples:
        assert table.row(speed, gap, bound) == mask_row(True, speed, gap, *args, bound)
    # the bound is part of the key: the same (speed, gap) under two bounds gives two rows
    assert table.row(12.0, math.inf, 9.26) != table.row(12.0, math.inf, None)


def test_mask_table_refuses_nan() -> None:
    table = MaskTable(0.1, 15.0, 5.0, 1.0)
    with pytest.raises(ValueError):
        table.row(math.nan, 10.0)
    with pytest.raises(ValueError):
        table.row(3.0, math.nan)
    with pytest.raises(ValueError):
        table.row(3.0, 10.0, math.nan)


# ---------------------------------------------------------------------------------- SUMO episodes
def reference_step_check(env) -> None:
    """Everything the optimised env exposes, recomputed the slow way from SUMO getters."""
    vehicle = libsumo.vehicle
    spec = env.spec
    obs, masks = env.get_obs(), env.get_avail_actions()
    for slot, vid in enumerate(env.holders):
        if vid is None:
            reading = None
            assert env.readings[slot] is None
        else:
            x, y = vehicle.getPosition(vid)
            qz, qw = yaw_quaternion(heading_from_sumo_angle(vehicle.getAngle(vid)))
            reading = OdomReading(0, vid, x, y, qz, qw, vehicle.getSpeed(vid))
            assert env.readings[slot] == reading
            leader = vehicle.getLeader(vid, spec.lookahead_m)
            expected_gap = (
                leader[1] + env.config.scenario.idm_min_gap_m if leader and leader[0] else math.inf
            )
            assert env.front_gaps_m[slot] == expected_gap
            assert env.obstacle_gaps_m[slot] <= env.front_gaps_m[slot]
        ref_obs, ref_mask = observe(spec, slot, reading, env.obstacle_gaps_m[slot])
        assert obs[slot].tobytes() == np.array(ref_obs, dtype=np.float32).tobytes()
        if env.config.cav_driver == "policy":
            assert masks[slot].tolist() == ref_mask
    state = env.get_state()
    assert state.tobytes() == np.concatenate(obs).tobytes()
    # holders: the front-most vehicle of each incoming lane not yet on its exit edge
    best: dict[int, tuple[float, str]] = {}
    for vid in vehicle.getIDList():
        if vehicle.getRoadID(vid) in OUT_EDGES:
            continue
        lane = env.sumo.departed_lane[vid]
        slot = {f"{a}_in_{i}": 2 * k + i for k, a in enumerate("nwse") for i in (0, 1)}.get(lane)
        if slot is None:
            continue
        pos = env.sumo.route_offset_m[vid] + vehicle.getDistance(vid)
        if slot not in best or pos > best[slot][0]:
            best[slot] = (pos, vid)
    assert env.holders == [best[s][1] if s in best else None for s in range(env.n_agents)]
    # metrics: the loop over every vehicle, in SUMO's (sorted) order
    ids = sorted(vehicle.getIDList())
    total = 0.0
    for vid in ids:
        total += vehicle.getSpeed(vid)
    expected = total / len(ids) if ids else math.nan
    last = env.metrics.speed_series[-1] if env.metrics.speed_series else None
    if last is not None:
        assert bits((last,)) == bits((expected,)) or (math.isnan(last) and math.isnan(expected))


@pytest.mark.sumo
@pytest.mark.parametrize(
    ("shield", "driver", "policy"),
    [(True, "policy", "keep"), (True, "policy", "random"), (False, "policy", "accelerate"),
     (True, "sumo", "keep")],
)
def test_env_equals_reference_path(make_pymarl_env, shield, driver, policy) -> None:
    env = make_pymarl_env(density=300, road_side="zones" if shield else "none",
                          cav_driver=driver, episode_steps=120)
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        reference_step_check(env)
        done = False
        while not done:
            masks = env.get_avail_actions()
            if policy == "keep":
                actions = [fallback_action(m) for m in masks]
            elif policy == "accelerate":
                actions = [int(max(np.flatnonzero(m), key=lambda i: ACCELERATIONS_MPS2[i]))
                           for m in masks]
            else:
                actions = [int(rng.choice(np.flatnonzero(m))) for m in masks]
            fallback = [int(s) for s in rng.integers(0, 8, size=2)] if rng.random() < 0.2 else []
            _, terminated, info = env.step(actions, fallback_slots=fallback)
            reference_step_check(env)
            done = terminated or info["truncated"]


@pytest.mark.sumo
def test_get_obs_and_masks_are_fresh_copies(make_pymarl_env) -> None:
    """The env reuses its arrays between unchanged steps: what it hands out must not alias them."""
    env = make_pymarl_env(density=150)
    env.reset(seed=0)
    for _ in range(3):
        obs, masks, state = env.get_obs(), env.get_avail_actions(), env.get_state()
        before = (env.get_state().tobytes(), np.stack(env.get_avail_actions()).tobytes())
        for row in obs:
            row[:] = -7.0
        for row in masks:
            row[:] = 0
        state[:] = 9.0
        assert (env.get_state().tobytes(), np.stack(env.get_avail_actions()).tobytes()) == before
        env.step([fallback_action(m) for m in env.get_avail_actions()])
