"""The junction safety shield: which slot vehicles may enter the junction now, as a pure function.

Why: a CAV observes only itself (the paper's partial observability), so its network cannot see a
crossing vehicle coming; trained with the paper's reward alone it learns to accept junction
crashes. The shield is the road-side half of the safety design. Each step it grants the junction to
a set of slot vehicles whose movements do not conflict, and gives every other slot vehicle a
virtual obstacle at its stop line (the end of its approach lane), which the mask's stopping rule
(:mod:`cav_core.masks`, rule 5) makes it able to stop short of. The CAV's own network still
chooses every acceleration; the shield only narrows the available ones.

Rule, every step:

1. Two movements conflict when the conflict table says so (``conflicts``): ``conflicts[i]`` is the
   set of slots whose movements can meet slot ``i``'s inside the junction. The environment reads
   it from the generated network (:func:`sim_bridge.conflicts.junction_conflicts`: SUMO's foe
   matrix, united with a footprint-clearance check of the lanes' centre lines through the
   junction). The default, :data:`CONFLICTS`, is the layout-only reference and fallback
   (:func:`movements_conflict`): every pair from different arms conflicts unless both go straight
   on from opposite arms; conservative on purpose, it also holds apart pairs that never touch
   (opposite left turns, and a through with the left turn that exits beside it). Movements of the
   same arm use separate lanes and never conflict in either table.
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

The argument uses the table only through "two conflicting movements are never both granted or
occupying" (symmetry makes the check of rule 3 the same whichever of two vehicles comes first),
so it holds for any symmetric, irreflexive table; that the vehicles it lets into the junction
together never touch is the table's promise (for the geometric one, its centre-line
clearance check and the libsumo tests of :mod:`tests.test_conflicts`).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

from cav_core.layout import ARMS, SLOTS
from cav_core.masks import MAX_BRAKE_MPS2, stopping_slack_m


def movements_conflict(slot_a: int, slot_b: int) -> bool:
    """Whether the two slots conflict under the layout-only rule (rule 1's fallback): different
    arms, unless both are opposite throughs."""
    a, b = SLOTS[slot_a], SLOTS[slot_b]
    if a.arm == b.arm:
        return False
    opposite = (ARMS.index(a.arm) - ARMS.index(b.arm)) % 4 == 2
    return not (opposite and a.movement == "through" and b.movement == "through")


CONFLICTS: tuple[frozenset[int], ...] = tuple(
    frozenset(j for j in range(len(SLOTS)) if movements_conflict(i, j)) for i in range(len(SLOTS))
)
"""``CONFLICTS[i]``: the slots whose movements conflict with slot ``i``'s under the layout-only
rule of :func:`movements_conflict`: the conservative reference table, and the default of
:func:`stop_line_obstacles`."""


@dataclass(frozen=True)
class JunctionState:
    """What the road side decided this step, slot by slot (each field has one entry per slot):
    the shield's obstacles, and what the V2I topic tells the CAVs (:mod:`msgs_schema.topics`,
    ``/intersection/junction``)."""

    obstacles: list[float]
    """Distance to the obstacle the mask must stop the vehicle short of (``inf``: none)."""
    granted: list[bool]
    """An approaching vehicle the road side lets enter now."""
    inside: list[bool]
    """A vehicle that holds the junction: past its stop line, or left to SUMO
    (:mod:`cav_core.takeover`)."""
    rank: list[int]
    """Place in the order of urgency among the approaching vehicles (0 first); -1 for the others."""
    clearing_conflicts: list[int]
    """Released vehicles of movements that conflict with the slot's, still inside the junction
    (under the zone rule, :mod:`cav_core.zones`: earlier conflicting vehicles that have not yet
    cleared their zone with it)."""
    zone_wait_s: list[float] = field(default_factory=list)
    """Zone rule only (empty under the box rule): rough time until the zone the slot vehicle
    waits for clears (0: none; :attr:`cav_core.zones.ZoneDecision.wait_s`)."""


def junction_state(
    occupied: Sequence[bool],
    stop_line_m: Sequence[float],
    speeds_mps: Sequence[float],
    clearing_slots: Collection[int] = (),
    brake_mps2: float = MAX_BRAKE_MPS2,
    *,
    conflicts: Sequence[Collection[int]] = CONFLICTS,
    sumo_driven: Collection[int] = (),
) -> JunctionState:
    """The rule of the module, with every decision it makes (see :func:`stop_line_obstacles`
    for the arguments). ``sumo_driven``: occupied slots whose vehicle SUMO still drives because
    it could not be taken over safely; each holds the junction like a vehicle inside it."""
    n = len(occupied)
    if not len(stop_line_m) == len(speeds_mps) == len(conflicts) == n:
        raise ValueError(
            "occupied, stop_line_m, speeds_mps and conflicts must have one entry per slot"
        )
    deferred = set(sumo_driven)
    occupying = set(clearing_slots) | deferred
    inside = [False] * n
    approaching = []
    for slot in range(n):
        if not occupied[slot]:
            continue
        if stop_line_m[slot] < 0.0 or slot in deferred:
            occupying.add(slot)
            inside[slot] = True
        else:
            slack = stopping_slack_m(stop_line_m[slot], speeds_mps[slot], brake_mps2)
            approaching.append((slack, slot))
    obstacles = [math.inf] * n
    granted_flags = [False] * n
    rank = [-1] * n
    granted = set(occupying)
    for place, (_, slot) in enumerate(sorted(approaching)):
        rank[slot] = place
        if granted.isdisjoint(conflicts[slot]):
            granted.add(slot)
            granted_flags[slot] = True
        else:
            obstacles[slot] = stop_line_m[slot]
    clearing = list(clearing_slots)
    clearing_conflicts = [sum(1 for c in clearing if c in conflicts[slot]) for slot in range(n)]
    return JunctionState(obstacles, granted_flags, inside, rank, clearing_conflicts)


def stop_line_obstacles(
    occupied: Sequence[bool],
    stop_line_m: Sequence[float],
    speeds_mps: Sequence[float],
    clearing_slots: Collection[int] = (),
    brake_mps2: float = MAX_BRAKE_MPS2,
    *,
    conflicts: Sequence[Collection[int]] = CONFLICTS,
) -> list[float]:
    """The virtual obstacle of every slot: ``inf`` if granted (or empty), else its stop line.

    Args:
        occupied: length ``n``, whether each slot holds a vehicle.
        stop_line_m: length ``n``, distance from the front bumper to the stop line; negative once
            the vehicle is inside the junction (it then occupies the junction, rule 2).
        speeds_mps: length ``n``, current speeds.
        clearing_slots: origin slots of released vehicles still inside the junction (repeats
            allowed).
        brake_mps2: the braking the stopping slack assumes.
        conflicts: length ``n``, the conflict table (rule 1); must be symmetric and irreflexive.
            Default: the conservative :data:`CONFLICTS`.

    Returns:
        length ``n``: distance to the obstacle the mask must stop the vehicle short of.
    """
    return junction_state(
        occupied, stop_line_m, speeds_mps, clearing_slots, brake_mps2, conflicts=conflicts
    ).obstacles
