"""The safe fallback: the action a slot gets when its command is late, missing or invalid.

The reproduction of a real crash: the fallback used to be SUMO's car-following, which does not
know the safety shield's hold; a held left-turner on the fallback accelerated into its stop line
and ran it into a crossing vehicle. With the shield on, the fallback now takes
:func:`cav_core.fallback.fallback_action` of the slot's own mask, which keeps the hold. Here the
``accelerate`` rule drives the CAVs (the most aggressive masked driving) while occupied slots are
put on the fallback at random, the way late commands hit the ROS bridge: the junction stays free
of collisions, and each fallback step moves the vehicle exactly as the fallback action says.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cav_core.fallback import fallback_action
from cav_core.kinematics import next_speed, step_distance
from cav_core.masks import mask_row
from cav_nodes.policies import TeamPolicy
from msgs_schema.actions import ACCELERATIONS_MPS2, DECELERATION_ACTIONS, NOOP_ACTION

DT, VMAX = 0.1, 15.0

# ---------------------------------------------------------------------- the rule, without SUMO


def test_fallback_action_hand_checked() -> None:
    assert fallback_action([1, 1, 1, 1, 1, 1, 1]) == NOOP_ACTION
    assert fallback_action([0, 0, 0, 1, 0, 0, 0]) == NOOP_ACTION
    assert fallback_action([0, 0, 0, 0, 1, 1, 1]) == 4  # -1.5 m/s^2, the mildest braking
    assert fallback_action([0, 0, 0, 0, 0, 1, 1]) == 5  # -2.5
    assert fallback_action([0, 0, 0, 0, 0, 0, 1]) == 6  # -3.5, full braking
    assert fallback_action([0, 1, 1, 0, 0, 0, 1]) == 1  # +2.5 is closer to 0 than -3.5
    assert fallback_action(np.array([0, 0, 0, 0, 0, 1, 0], dtype=np.int8)) == 5
    with pytest.raises(ValueError, match="no available action"):
        fallback_action([0] * 7)


@given(st.lists(st.integers(0, 1), min_size=7, max_size=7).filter(any))
def test_fallback_action_is_the_noop_or_the_mildest_available(mask: list[int]) -> None:
    action = fallback_action(mask)
    assert mask[action] == 1
    if mask[NOOP_ACTION]:
        assert action == NOOP_ACTION
    else:
        mildest = min(abs(ACCELERATIONS_MPS2[i]) for i in range(7) if mask[i])
        assert abs(ACCELERATIONS_MPS2[action]) == mildest


@given(
    st.floats(0.0, 15.0),
    st.floats(0.0, 200.0) | st.just(math.inf),
    st.none() | st.just(1.0),
)
def test_fallback_never_accelerates_on_a_real_mask(
    speed: float, gap: float, margin: float | None
) -> None:
    """On any mask the rule can produce, the fallback keeps the speed or brakes: the no-op is
    masked only where every acceleration is too (too close, or the stopping rule bites)."""
    row = mask_row(True, speed, gap, DT, VMAX, 5.0, margin)
    action = fallback_action(row)
    assert row[action] == 1
    assert action == NOOP_ACTION or action in DECELERATION_ACTIONS


# ---------------------------------------------------------------------- with real libsumo


@dataclass
class Run:
    """What a driven batch of episodes did."""

    episodes: int = 0
    occupied_slot_steps: int = 0
    fallback_slot_steps: int = 0
    braking_fallbacks: int = 0
    """Fallback slot-steps whose mask forbade the no-op (the fallback braked)."""
    held_fallbacks: int = 0
    """Fallback slot-steps of a vehicle held at its stop line by the shield (the crash's case)."""
    collisions: int = 0
    events: list[tuple[int, int, list[int], list[int]]] = field(default_factory=list)
    """``(seed, step, collided slots, fallback slots of that step)`` of every collision."""


Chooser = Callable[[list[str | None], np.random.Generator], list[int]]


def bursts(probability: float, length: int) -> Chooser:
    """Each occupied slot not already in a burst starts one of ``length`` fallback steps with
    ``probability`` per step; a burst ends early when its vehicle leaves the slot."""
    left: dict[int, tuple[str, int]] = {}

    def choose(holders: list[str | None], rng: np.random.Generator) -> list[int]:
        chosen = []
        for slot, vid in enumerate(holders):
            if vid is None:
                left.pop(slot, None)
                continue
            current = left.get(slot)
            if current is not None and current[0] != vid:
                current = None
            if current is None and rng.random() < probability:
                current = (vid, length)
            if current is not None:
                chosen.append(slot)
                current = (vid, current[1] - 1)
            if current is not None and current[1] > 0:
                left[slot] = current
            else:
                left.pop(slot, None)
        return chosen

    return choose


def drive(env, seeds, choose: Chooser, rng_seed: int) -> Run:
    """``accelerate`` on every slot, ``choose`` putting slots on the fallback each step."""
    team = TeamPolicy.build("accelerate")
    rng = np.random.default_rng(rng_seed)
    run = Run()
    for seed in seeds:
        env.reset(seed=seed)
        team.reset(seed)
        done = False
        while not done:
            holders = list(env.holders)
            masks = env.get_avail_actions()
            fallback = choose(holders, rng)
            actions = team.act(env.get_obs(), masks, holders)
            run.occupied_slot_steps += sum(vid is not None for vid in holders)
            for slot in fallback:
                run.braking_fallbacks += not masks[slot][NOOP_ACTION]
                run.held_fallbacks += env.obstacle_gaps_m[slot] < env.front_gaps_m[slot]
            _, terminated, info = env.step(actions, fallback_slots=fallback)
            assert info["fallback_slots"] == sorted(fallback)
            run.fallback_slot_steps += len(info["fallback_slots"])
            if info["collisions"]:
                run.collisions += info["collisions"]
                run.events.append((seed, env.steps, info["collided_slots"], fallback))
            done = terminated or info["truncated"]
        run.episodes += 1
    return run


EPISODES = 40
"""Per scheme and density: about 5 s each on one core (an episode is 200 steps)."""
CONTROL_EPISODES = 25
SCHEMES = {
    "bursts": (0.02, 3),  # (a) 3-step bursts starting with probability 0.02 per slot-step
    "single": (0.05, 1),  # (b) single steps with probability 0.05
}


@pytest.mark.sumo
@pytest.mark.parametrize("density", [150, 300])
@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_random_fallback_steps_cause_no_collision(make_pymarl_env, scheme, density) -> None:
    probability, length = SCHEMES[scheme]
    env = make_pymarl_env(density=density)
    assert env.config.shielded
    run = drive(env, range(1000, 1000 + EPISODES), bursts(probability, length), rng_seed=density)
    assert run.collisions == 0, f"collisions (seed, step, collided, fallback): {run.events}"
    # The fallback was exercised, at the intended rate, in the situations that matter.
    assert run.episodes == EPISODES and run.occupied_slot_steps > EPISODES * 200 * 4
    assert run.fallback_slot_steps > 500, run
    expected = length * probability / (1 + (length - 1) * probability)  # share of slot-steps
    share = run.fallback_slot_steps / run.occupied_slot_steps
    assert 0.7 * expected < share < 1.3 * expected, (share, expected)
    assert run.held_fallbacks > 500, run  # held vehicles on the fallback: the crash's situation
    assert run.braking_fallbacks > 0, run


@pytest.mark.sumo
def test_sumo_car_following_as_fallback_crashes_under_the_same_scheme(
    make_pymarl_env, monkeypatch
) -> None:
    """Control: the same scheme detects the old bug. With SUMO's car-following as the fallback
    under the shield (the behaviour before the fix, through the environment's private switch),
    held vehicles on the fallback accelerate, lose their stopping margin, run their stop line
    and collide in the junction (seed 1000 at step 85, for instance: the held east-through
    vehicle gained speed on two fallback steps, crossed its line at 3.5 m/s and was hit by the
    granted south-through one, 6 m from its own line at 14.9 m/s)."""
    env = make_pymarl_env(density=300)
    monkeypatch.setattr(env, "_masked_fallback", False)
    seeds = range(1000, 1000 + CONTROL_EPISODES)
    run = drive(env, seeds, bursts(*SCHEMES["single"]), rng_seed=300)
    assert run.collisions > 0, run


@pytest.mark.sumo
def test_a_fallback_step_moves_the_vehicle_exactly_as_the_fallback_action(
    make_pymarl_env,
) -> None:
    """Shield on: a fallback slot-step is the fallback action of the slot's mask, through the
    paper's kinematics, to 1e-9 (speed and distance); requests for empty slots are dropped."""
    from sim_bridge.sumo_sim import ODOMETER

    env = make_pymarl_env(density=300)
    team = TeamPolicy.build("accelerate")
    rng = np.random.default_rng(7)
    checked = braked = held = 0
    for seed in range(2000, 2006):
        env.reset(seed=seed)
        team.reset(seed)
        done = False
        while not done:
            masks = env.get_avail_actions()
            requested = [s for s in range(8) if rng.random() < 0.2]
            before = {}
            for slot in requested:
                vid = env.holders[slot]
                if vid is not None:
                    raw = env.sumo.raw[vid]
                    before[slot] = (vid, env.sumo.speed(vid), raw[ODOMETER], masks[slot])
                    held += env.obstacle_gaps_m[slot] < env.front_gaps_m[slot]
            actions = team.act(env.get_obs(), masks, env.holders)
            _, terminated, info = env.step(actions, fallback_slots=requested)
            assert info["collisions"] == 0
            assert info["fallback_slots"] == sorted(before)
            for vid, speed, odometer, mask in before.values():
                if vid not in env.sumo.raw:
                    continue
                accel = ACCELERATIONS_MPS2[fallback_action(mask)]
                assert env.sumo.speed(vid) == pytest.approx(
                    next_speed(speed, accel, DT, VMAX), abs=1e-9
                )
                assert env.sumo.raw[vid][ODOMETER] - odometer == pytest.approx(
                    step_distance(speed, accel, DT, VMAX), abs=1e-9
                )
                checked += 1
                braked += accel < 0.0
            done = terminated or info["truncated"]
    assert checked > 1000 and braked > 0 and held > 0, (checked, braked, held)
