"""When the road side takes a slot vehicle over from SUMO: only once it can keep it safe.

Why: the junction shield (:mod:`cav_core.shield`) is collision-free from states it built itself:
every vehicle it holds can still stop at its stop line. A warm start (SUMO-driven traffic first)
or a vehicle that takes a slot at speed can hand it a vehicle that is already *committed* (it can
no longer stop short of its stop line, or is inside the junction) while another committed vehicle
of a conflicting movement is there too. No choice of accelerations for both can then be promised
safe, and measured here the shield crashed in such starts (about 1 warm-started episode in 8 at
300 veh/h/lane with the ``random`` policy).

Rule, each step, for every slot vehicle not yet taken over (a *candidate*):

- *committed*: ``d < 0`` (past its stop line), or moving with ``d - v^2 / (2 b) <`` 1 cm (full
  braking of the action table, ``b``, cannot stop it before the line; the centimetre covers the
  at most ``b*dt^2/8`` = 4.4 mm the mask's full braking loses on the step that brings it to
  rest); ``d``: distance to the stop line. A vehicle at rest before its line is never committed.
- A candidate that is not committed is taken over: the shield can hold it (if its slack is
  below the mask's margin, the stopping rule leaves it full braking only, and it stops before
  the line).
- A committed candidate is taken over only if no other slot vehicle that conflicts with its
  movement is committed (taken over or not) and no released vehicle of a conflicting movement is
  still clearing the junction. Otherwise SUMO keeps driving it, with every one of its own safety
  and right-of-way checks, and the shield counts it as occupying the junction (it holds every
  conflicting movement) until it is taken over or has crossed.

Why this is safe from any state: the shield's argument (its module docstring) needs that no two
conflicting vehicles the policy drives are committed at once. A vehicle the policy drives became
committed either under the shield (which never lets a held vehicle lose its ability to stop, and
grants only non-conflicting ones) or was taken over committed, which this rule allows only when no
conflicting vehicle is committed or clearing. Committed vehicles left to SUMO are resolved by SUMO
among themselves, as in SUMO-only traffic, while every conflicting vehicle of the policy is held
at its stop line (it is not committed, so it can stop there). From a cold start (every vehicle at
rest) every candidate is taken over at once, and in steady traffic a vehicle that takes its slot
committed finds its movement's conflicts held by its predecessor, so the rule changes nothing
there; it bites on warm starts and in congested continuous traffic.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

from cav_core.masks import MAX_BRAKE_MPS2, stopping_slack_m
from cav_core.shield import CONFLICTS

COMMIT_TOLERANCE_M = 0.01
"""Slack under which a moving vehicle counts as unable to stop before its line (m)."""


def committed(stop_line_m: float, speed_mps: float, brake_mps2: float = MAX_BRAKE_MPS2) -> bool:
    """Whether a vehicle is past its stop line or can no longer stop before it (the rule)."""
    if stop_line_m < 0.0:
        return True
    return speed_mps > 0.0 and (
        stopping_slack_m(stop_line_m, speed_mps, brake_mps2) < COMMIT_TOLERANCE_M
    )


def take_over(
    occupied: Sequence[bool],
    controlled: Sequence[bool],
    stop_line_m: Sequence[float],
    speeds_mps: Sequence[float],
    clearing_slots: Collection[int] = (),
    conflicts: Sequence[frozenset[int]] = CONFLICTS,
    brake_mps2: float = MAX_BRAKE_MPS2,
) -> list[bool]:
    """Which slot vehicles the policy drives after this step (the module's rule).

    Args:
        occupied: length ``n``, whether each slot holds a vehicle.
        controlled: length ``n``, whether the policy already drives it (kept: never given back).
        stop_line_m: length ``n``, distance from the front bumper to the stop line (negative
            past it).
        speeds_mps: length ``n``, current speeds.
        clearing_slots: origin slots of released vehicles still inside the junction.
        conflicts: ``conflicts[i]``, the slots whose movements conflict with slot ``i``'s.

    Returns:
        length ``n``: ``True`` where the policy drives the slot's vehicle from now on.
    """
    n = len(occupied)
    if not len(controlled) == len(stop_line_m) == len(speeds_mps) == n:
        raise ValueError("occupied, controlled, stop_line_m and speeds_mps need one entry per slot")
    is_committed = [
        occupied[s] and committed(stop_line_m[s], speeds_mps[s], brake_mps2)
        for s in range(n)
    ]
    clearing = set(clearing_slots)
    result = []
    for slot in range(n):
        if not occupied[slot]:
            result.append(False)
        elif controlled[slot] or not is_committed[slot]:
            result.append(True)
        else:
            blocked = any(
                (is_committed[other] or other in clearing) for other in conflicts[slot]
            )
            result.append(not blocked)
    return result
