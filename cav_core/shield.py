"""The junction safety shield: which slot vehicles may enter the junction now, as a pure function.

Why: a CAV observes only itself (the paper's partial observability), so its network cannot see a
crossing vehicle coming; trained with the paper's reward alone it learns to accept junction
crashes. The shield is the road-side half of the safety design. Each step it grants the junction to
a set of slot vehicles whose movements do not conflict, and gives every other slot vehicle a
virtual obstacle at its stop line (the end of its approach lane), which the mask's stopping rule
(:mod:`cav_core.masks`, rule 5) makes it able to stop short of. The CAV's own network still
chooses every acceleration; the shield only narrows the available ones.

Rule, every step:

1. Conflicts come from the layout (:func:`movements_conflict`): two movements from different arms
   conflict unless both go straight on from opposite arms (they use separate halves of the
   junction); movements of the same arm use separate lanes and never cross. Conservative on
   purpose: every crossing and every merge into the same exit counts, and opposite left turns too.
2. The junction is held for a movement while a conflicting vehicle occupies it: one that is past
   its stop line and still holds its slot, or one released at its exit edge whose rear has not yet
   left the junction (``clearing``).
3. The approaching slot vehicles are taken in order of urgency, the smallest stopping slack
   ``d - v^2 / (2 b)`` first (``d``: distance from the front bumper to the stop line; ties: the
   lower slot). Each is granted unless a vehicle already granted or occupying the junction
   conflicts with it; otherwise its obstacle is its stop line, at distance ``d``.

Why this is collision-free under the mask: a vehicle that is held keeps a slack of at least the
mask's margin, and the slack of any vehicle never grows (full braking keeps it, anything else
lowers it). So once a granted vehicle can no longer stop (slack below the margin), it stays ahead
of every held conflicting vehicle in the order and keeps its grant until it has crossed; and a
granted vehicle that loses its grant to a more urgent one still has the margin to stop. The first
vehicle in the order is always granted, so the rule cannot deadlock.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

from cav_core.layout import ARMS, SLOTS
from cav_core.masks import MAX_BRAKE_MPS2, stopping_slack_m


def movements_conflict(slot_a: int, slot_b: int) -> bool:
    """Whether vehicles of the two slots can meet inside the junction (rule 1)."""
    a, b = SLOTS[slot_a], SLOTS[slot_b]
    if a.arm == b.arm:
        return False
    opposite = (ARMS.index(a.arm) - ARMS.index(b.arm)) % 4 == 2
    return not (opposite and a.movement == "through" and b.movement == "through")


CONFLICTS: tuple[frozenset[int], ...] = tuple(
    frozenset(j for j in range(len(SLOTS)) if movements_conflict(i, j)) for i in range(len(SLOTS))
)
"""``CONFLICTS[i]``: the slots whose movements conflict with slot ``i``'s."""


def stop_line_obstacles(
    occupied: Sequence[bool],
    stop_line_m: Sequence[float],
    speeds_mps: Sequence[float],
    clearing_slots: Collection[int] = (),
    brake_mps2: float = MAX_BRAKE_MPS2,
) -> list[float]:
    """The virtual obstacle of every slot: ``inf`` if granted (or empty), else its stop line.

    Args:
        occupied: length ``n``, whether each slot holds a vehicle.
        stop_line_m: length ``n``, distance from the front bumper to the stop line; negative once
            the vehicle is inside the junction (it then occupies the junction, rule 2).
        speeds_mps: length ``n``, current speeds.
        clearing_slots: origin slots of released vehicles still inside the junction (repeats
            allowed).

    Returns:
        length ``n``: distance to the obstacle the mask must stop the vehicle short of.
    """
    n = len(occupied)
    if not len(stop_line_m) == len(speeds_mps) == n:
        raise ValueError("occupied, stop_line_m and speeds_mps must have one entry per slot")
    occupying = set(clearing_slots)
    approaching = []
    for slot in range(n):
        if not occupied[slot]:
            continue
        if stop_line_m[slot] < 0.0:
            occupying.add(slot)
        else:
            slack = stopping_slack_m(stop_line_m[slot], speeds_mps[slot], brake_mps2)
            approaching.append((slack, slot))
    obstacles = [math.inf] * n
    granted = set(occupying)
    for _, slot in sorted(approaching):
        if CONFLICTS[slot].isdisjoint(granted):
            granted.add(slot)
        else:
            obstacles[slot] = stop_line_m[slot]
    return obstacles
