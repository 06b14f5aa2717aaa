"""The zone road side: conflicting vehicles share the junction, only their conflict zones are held.

Why: the box rule (:mod:`cav_core.shield`) holds a movement while any conflicting vehicle is
anywhere in the junction, although two crossing paths share only a few metres. Measured here it
caps first-come-first-served at 72 % of the physical limit at 150 veh/h/lane and 45 % at 300, and
no order of grants and no behaviour of the vehicles recovers that. This rule reserves the zones
where two paths actually meet instead.

Geometry (:mod:`sim_bridge.conflicts` reads it from the generated network): every slot has an arc
coordinate ``u`` along its route, 0 at its stop line; a vehicle whose front is at ``u`` covers the
centre-line arc ``[u - L, u]``. For every pair of conflicting movements ``(i, j)`` the zone
``Z_ij = [start, end]`` is the stretch of ``i``'s line that comes close enough to ``j``'s line for
footprints to touch; so two vehicles of the pair can touch only while *both* are in their zones
of the pair (``u >= start`` and ``u - L <= end`` on each side). A vehicle has *cleared* a zone
once ``u - L > end``; it never comes back (vehicles only move forward). The *hold point* ``h`` of
a slot is its earliest zone start, or its stop line if that is earlier.

Participants: the slot vehicles (those the policy drives, those SUMO still drives because the
road side could not take them over safely yet, and candidates for being taken over); each lane's
*followers* within braking range of their hold point (SUMO drives them behind the slot vehicle;
the road side can only cap their speed); and the vehicles released to SUMO at their exit edge
that have not yet cleared their zones. A participant is *committed* if it is past its hold point
or can no longer stop before it (full braking ``b``, the action table's strongest deceleration,
leaves less than :data:`cav_core.takeover.COMMIT_TOLERANCE_M` of slack); anything SUMO drives on
its own counts as committed. A participant is *moving* if it is committed and no zone holds it
(rule 2): it only ever waits for its leader.

Rule, each step:

1. **The order.** Committed participants come first, in the order they had at the previous step
   (a new participant that is committed comes after those, by its slack to its hold point, then
   its slot); every other participant follows, *overdue* ones first (held for
   :data:`MAX_HOLD_S` in a row), then the smallest stopping slack ``h - u - v^2 / (2 b)`` (ties:
   the lower slot). So the order of committed vehicles never changes, and the order among those
   that can still stop is free: urgency, with a bound on waiting.
2. **The zones.** Going through the order, a participant is *active* (it may be in its zones)
   if it is committed, driven by SUMO, granted or following. Its *holders* are the earlier active
   participants of conflicting movements that have not cleared their zone with it, and any
   participant physically in such a zone now. A policy-driven participant or follower ``p`` that
   is not committed is

   - *granted* if it has no holders: no zone obstacle;
   - *following* if every holder is moving (or released) and should have cleared by about the
     time ``p`` could get there (:data:`FOLLOW_LEAD_S`): its obstacle is the start of the first of
     their zones on its path, which can lie inside the junction; each holder leaves that zone
     without waiting for anything, so ``p`` arrives as it clears;
   - *held* otherwise: its obstacle is its hold point (here the stop line). A held vehicle blocks
     nobody behind it in the order, unless it is overdue: then it is active and reserves its
     zones, so no lane waits for ever.

   The mask's stopping rule (:mod:`cav_core.masks`, rule 5) keeps every policy-driven vehicle
   able to stop short of its obstacle; a follower's speed is capped so that it can stop short of
   its obstacle (:func:`follower_speed_cap`), and a granted follower drives on behind its leader,
   so a lane's queue crosses as a platoon. A committed participant waits only if it was following
   (at the zone of a moving holder), or in states the rule did not build (a warm start with
   vehicles already inside, a vehicle SUMO had to keep): there it waits at the first zone ahead of
   it that a holder still holds.
3. **Taking over.** A candidate (a slot vehicle SUMO drives) that is not committed is taken over
   (it can stop at its hold point, before every zone). A committed candidate is taken over only
   if it can stop short of every zone of an earlier conflicting participant that has not been
   cleared (with the tolerance above); otherwise SUMO keeps driving it, with its own right-of-way
   checks, and it takes its place in the order like any committed participant. (A follower the
   rule granted becomes the slot vehicle with its zones already cleared for it.)
4. **Passing the slot on.** As under the box rule, a slot vehicle keeps its slot until its front
   reaches its exit edge; SUMO then drives it on with car-following only (no junction
   right-of-way, which it no longer needs: every earlier conflicting vehicle has cleared its
   zones, every later one waits for it), and it stays a participant until it has cleared its
   zones. Releasing it as soon as it is inside and moving was measured worse (SUMO's IDM crosses
   slower than the policy).

Why no two vehicles of conflicting movements ever touch (under the mask, from states this rule
built). Take two of them, ``q`` before ``p`` in the order. If ``q`` is not active it is held and
can stop short of its hold point, so it is in none of its zones. If it is active and has not
cleared ``Z_qp``, it is one of ``p``'s holders, so ``p``'s obstacle lies at or before the start
of ``Z_pq`` (granted needs no holders; following stops at the first holder's zone; held at the
hold point, before every zone), and the invariant says ``p`` can stop short of it. *Invariant:
every vehicle can stop short of its obstacle.* It holds from step to step because (a) the mask
keeps it (rule 5: full braking keeps the stopping slack, or loses at most ``b dt^2 / 8`` =
4.4 mm on the step that stops it, under the tolerance), and so does a follower's cap; (b) the
relative order of two committed participants never changes, and a committed participant only
ever moves ahead of participants that are not committed, so a new holder can only appear ahead
of a vehicle that is not committed; (c) such a vehicle can stop short of its hold point, hence
short of every one of its zones, whatever obstacle it gets; (d) a committed candidate enters the
order only where rule 3 has checked that it can stop short of every zone still held ahead of it.
Zones once cleared are never re-entered. So ``p`` is never in ``Z_pq`` while ``q`` is in
``Z_qp``: they never touch. The argument needs of the geometry only the zone guarantee above,
and of the mask only rule 5; SUMO-driven participants are resolved by SUMO's own checks, as under
the box rule.

Why it cannot deadlock: every wait follows the order (a participant only waits for earlier
ones, or for one physically in its zone, which in states the rule built is earlier too), so the
waits-for relation has no cycle. In states the rule built a committed participant waits only
while following, that is for a moving holder, which waits for nothing but its leader on its own
lane; released vehicles drive on with car-following only and the exit lanes are free. So nothing
inside the junction waits for a vehicle that waits, two vehicles inside can never wait for each
other, and once the committed vehicles have cleared, the first participant that can still stop
is granted. Overdue participants bound how long any lane waits: an overdue one goes first among
those that can stop and, while held, keeps every later conflicting one out, so it is granted as
soon as the committed ones ahead of it have cleared. (A policy may still choose to stop; that is
its choice, not a deadlock.)
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from cav_core.masks import MAX_BRAKE_MPS2
from cav_core.takeover import COMMIT_TOLERANCE_M
from cav_core.zone_table import ZoneTable
from msgs_schema.actions import ACCELERATIONS_MPS2

MAX_ACCEL_MPS2 = max(ACCELERATIONS_MPS2)
"""The action table's strongest acceleration (m/s^2)."""

POLICY, CANDIDATE, FOLLOWER, SUMO, RELEASED = (
    "policy", "candidate", "follower", "sumo", "released"
)
DRIVERS: tuple[str, ...] = (POLICY, CANDIDATE, FOLLOWER, SUMO, RELEASED)
"""Who drives a participant: the policy; SUMO, until the rule may take it over (``candidate``);
SUMO's car-following behind the slot vehicle of its lane, with a speed cap the road side sets
while it is held (``follower``); SUMO, because the rule could not take it over, or a vehicle
already inside the junction that the rule never granted (``sumo``); SUMO, after it was released
from its slot at its exit edge (``released``)."""

class Participant(NamedTuple):
    """A vehicle the rule orders: a slot vehicle, or a released one still in its zones.

    A named tuple, not a dataclass: the road side builds a dozen every step, and a frozen
    dataclass costs about three times as much to build."""

    vid: str
    slot: int
    """The movement (the slot its vehicle departed in)."""
    front_m: float
    """Arc position of the front bumper along the movement (0: the stop line)."""
    speed_mps: float
    driver: str
    """One of :data:`DRIVERS`."""


@dataclass(frozen=True)
class ZoneDecision:
    """What the rule decided this step."""

    order: tuple[str, ...]
    """Every participant, first to last: what the next step's ``previous_order`` is."""
    committed: frozenset[str]
    obstacle_m: dict[str, float]
    """Policy-driven participant -> distance from its front to the first zone it may not enter
    (``inf``: none)."""
    blocker: dict[str, str]
    """Policy-driven participant with a zone obstacle -> the participant holding that zone."""
    wait_s: dict[str, float]
    """Policy-driven participant with a zone obstacle -> rough time until that zone clears: the
    holder's remaining distance over its speed (at least 1 m/s), at most :data:`MAX_WAIT_S`."""
    waiting_for: dict[str, int]
    """Policy-driven participant -> how many earlier conflicting participants have not cleared
    their zone with it."""
    taken_over: frozenset[str]
    """Candidates the policy drives from now on."""
    deferred: frozenset[str]
    """Candidates (and earlier deferred vehicles) SUMO keeps driving."""
    clear: frozenset[str]
    """Policy-driven participants no earlier participant holds a zone of."""
    held: frozenset[str] = frozenset()
    """Participants held before their hold point (not granted, not following)."""


FOLLOW_LEAD_S = 0.5
"""A vehicle follows its moving holders only if they should clear their zones at most this long
after it could reach the first of them (:func:`time_to_cover`); otherwise it waits at its hold
point, where it blocks nobody. A heuristic of efficiency, not of safety: following and holding
are both safe. Measured on development seeds (30 warm episodes at 300 veh/h/lane, average speed
of ``accelerate``): always following 7.61 m/s, 3 s 7.82, 1 s 7.97, 0.5 s 8.18, 0 s 8.16, -0.5 s
8.15, -1.5 s 7.57."""


def time_to_cover(
    distance_m: float, speed_mps: float, accel_mps2: float = MAX_ACCEL_MPS2,
    v_max_mps: float = 15.0,
) -> float:
    """Shortest time to cover ``distance_m`` from ``speed_mps`` at ``accel_mps2`` up to
    ``v_max_mps`` (s; 0 for a distance <= 0)."""
    if distance_m <= 0.0:
        return 0.0
    t_top = max(0.0, (v_max_mps - speed_mps) / accel_mps2)
    d_top = speed_mps * t_top + 0.5 * accel_mps2 * t_top * t_top
    if d_top >= distance_m:
        root = math.sqrt(speed_mps * speed_mps + 2.0 * accel_mps2 * distance_m)
        return (root - speed_mps) / accel_mps2
    return t_top + (distance_m - d_top) / v_max_mps


MAX_HOLD_S = 15.0
"""A participant held before its hold point for this long is *overdue*: it goes first among the
participants that can still stop and reserves its zones while held (no lane is starved)."""
MAX_WAIT_S = 10.0
"""Cap of :attr:`ZoneDecision.wait_s`."""


Entry = tuple[str, int, float, float, str, float]
"""A placed participant in :func:`decide`: vid, slot, front, speed, driver, rear (front - L)."""


def decide(
    participants: Sequence[Participant],
    table: ZoneTable,
    previous_order: Sequence[str] = (),
    brake_mps2: float = MAX_BRAKE_MPS2,
    overdue: Collection[str] = (),
    v_max_mps: float = 15.0,
) -> ZoneDecision:
    """The rule of the module for one step.

    Args:
        participants: every slot vehicle and every released vehicle not yet clear of its zones
            (distinct ids; ``slot`` in range; ``driver`` one of :data:`DRIVERS`).
        table: the junction's zones.
        previous_order: the ``order`` of the previous step's decision (unknown ids ignored).
        brake_mps2: ``b``, the braking the commitment test assumes.
        overdue: participants held for :data:`MAX_HOLD_S` in a row (the caller counts).
        v_max_mps: the speed limit, for the timing of :data:`FOLLOW_LEAD_S`.

    Written for speed (it runs every step): each participant's stopping slack, commitment and
    rear position are computed once, and the pairwise tests are inlined. The same decisions, bit
    for bit, as the plain transcription of the rule it replaced (``tests/zones_reference.py``,
    compared on random states by ``tests/test_zones_fast.py``).
    """
    length = table.vehicle_length_m
    zones = table.zones
    hold = table.hold_point_m
    n = table.n_slots
    two_b = 2.0 * brake_mps2
    overdue_set = overdue if isinstance(overdue, (set, frozenset)) else set(overdue)
    previous = {vid: k for k, vid in enumerate(previous_order)}
    inf = math.inf
    # Per participant, once: (sort key, index, vid, slot, front, speed, driver, slack).
    committed: list[tuple[Any, ...]] = []
    free: list[tuple[Any, ...]] = []
    seen: set[str] = set()
    for index, p in enumerate(participants):
        vid, slot, front, speed, driver = p.vid, p.slot, p.front_m, p.speed_mps, p.driver
        if vid in seen:
            raise ValueError(f"participant {vid!r} listed twice")
        seen.add(vid)
        if not 0 <= slot < n or driver not in DRIVERS:
            raise ValueError(f"participant {p!r}: slot out of range or unknown driver")
        if speed != speed or front != front:
            raise ValueError(f"participant {vid!r}: NaN position or speed")
        slack = (hold[slot] - front) - speed * speed / two_b  # stopping_slack_m
        if (driver in (SUMO, RELEASED) or front > hold[slot]
                or (speed > 0.0 and slack < COMMIT_TOLERANCE_M)):
            committed.append((previous.get(vid, inf), slack, slot, index, vid, front, speed,
                              driver))
        else:
            free.append((vid not in overdue_set, slack, slot, index, vid, front, speed, driver))
    # The index breaks the remaining ties as a stable sort of the participants would.
    committed.sort()
    free.sort()

    # Rule 3 for committed candidates, in order: each is checked against those before it.
    # ``placed``: (vid, slot, front, speed, driver, rear = front - L), first to last.
    placed: list[Entry] = []
    taken_over: set[str] = set()
    deferred: set[str] = set()
    for _, _, slot, _, vid, front, speed, driver in committed:
        if driver == CANDIDATE:
            safe = True
            row = zones[slot]
            for _, q_slot, _, _, _, q_rear in placed:
                zone = zones[q_slot][slot]
                if zone is None or not q_rear <= zone[1]:
                    continue  # no conflict, or cleared
                start = row[q_slot][0]
                if (start - front) - speed * speed / two_b < COMMIT_TOLERANCE_M:
                    safe = False
                    break
            if safe:
                taken_over.add(vid)
                driver = POLICY
            else:
                deferred.add(vid)
                driver = SUMO
        elif driver == SUMO:
            deferred.add(vid)
        placed.append((vid, slot, front, speed, driver, front - length))
    for _, _, slot, _, vid, front, speed, driver in free:
        if driver == CANDIDATE:
            taken_over.add(vid)
            driver = POLICY
        placed.append((vid, slot, front, speed, driver, front - length))

    # Rule 2: obstacles of the policy-driven participants. ``active``: those that may be in
    # their zones (committed ones, and those granted this step), in order.
    committed_ids = {entry[4] for entry in committed}
    obstacle: dict[str, float] = {}
    blocker: dict[str, str] = {}
    wait: dict[str, float] = {}
    waiting_for: dict[str, int] = {}
    clear: set[str] = set()
    held: set[str] = set()
    active: list[Entry] = []
    # Only a participant at or past its hold point can be in a zone (every zone starts there or
    # later): the candidates for ``occupying``, with their place in the order.
    reached = [(j, q) for j, q in enumerate(placed) if q[2] >= hold[q[1]]]
    for k, q_entry in enumerate(placed):
        vid, slot, front, speed, driver, _ = q_entry
        if driver != POLICY and driver != FOLLOWER:
            active.append(q_entry)
            continue
        row = zones[slot]
        # (zone start on p's path, holder, how far the holder still has to go to clear its
        # zone with p (m, >= 0))
        holders: list[tuple[float, Entry, float]] = []
        for q in active:
            zone = row[q[1]]
            if zone is not None:
                end = zones[q[1]][slot][1]  # type: ignore[index]
                if q[5] <= end:  # not cleared
                    holders.append((zone[0], q, max(0.0, end + length - q[2])))
        for j, q in reached:
            if j <= k:
                continue
            zone = row[q[1]]
            if zone is not None:
                back = zones[q[1]][slot]
                if q[2] >= back[0] and q[5] <= back[1]:  # type: ignore[index]  # occupying
                    holders.append((zone[0], q, max(0.0, back[1] + length - q[2])))  # type: ignore[index]
        waiting_for[vid] = len(holders)
        if not holders:
            obstacle[vid] = inf
            clear.add(vid)
            active.append(q_entry)
            continue
        chosen: tuple[float, Entry, float] | None
        if vid in committed_ids:
            # Only from states the rule did not build: wait at the first held zone not yet
            # entered (none: drive on and clear the ones it is in).
            start, chosen = inf, None
            for entry in holders:
                if entry[0] > front and entry[0] < start:
                    start, chosen = entry[0], entry
            obstacle[vid] = start - front
            active.append(q_entry)
        else:
            # Following (rule 2) needs every holder moving (granted while committed) or
            # released, and the last of them clear by about when p could reach the first.
            follow = False
            first = holders[0]  # the first zone on p's path (the earliest listed on ties)
            for _, q, _ in holders:
                if not ((q[0] in clear and q[0] in committed_ids) or q[4] == RELEASED):
                    break
            else:
                latest = -inf  # the latest a holder clears (s)
                for entry in holders:
                    clears_s = entry[2] / max(entry[1][3], 1.0)
                    if clears_s > latest:
                        latest = clears_s
                    if entry[0] < first[0]:
                        first = entry
                follow = latest <= time_to_cover(first[0] - front, speed,
                                                 v_max_mps=v_max_mps) + FOLLOW_LEAD_S
            if follow:
                # Every holder drives through without waiting: p may follow up to the first of
                # their zones on its path, which each holder leaves for good.
                chosen = first
                obstacle[vid] = first[0] - front
                active.append(q_entry)
            else:
                held.add(vid)
                obstacle[vid] = hold[slot] - front
                chosen = holders[0]  # the one furthest from clearing (the earliest on ties)
                for entry in holders:
                    if entry[2] > chosen[2]:
                        chosen = entry
                if vid in overdue_set:
                    active.append(q_entry)  # it has waited long enough: it reserves its zones
        if chosen is not None:
            _, holder, remaining = chosen
            blocker[vid] = holder[0]
            wait[vid] = min(MAX_WAIT_S, remaining / max(holder[3], 1.0))
    return ZoneDecision(
        order=tuple(entry[0] for entry in placed),
        committed=frozenset(committed_ids),
        obstacle_m=obstacle,
        blocker=blocker,
        wait_s=wait,
        waiting_for=waiting_for,
        taken_over=frozenset(taken_over),
        deferred=frozenset(deferred),
        clear=frozenset(clear),
        held=frozenset(held),
    )


def cleared_all(table: ZoneTable, slot: int, front_m: float) -> bool:
    """Whether a vehicle of ``slot`` with its front at ``front_m`` has cleared every zone."""
    return front_m - table.vehicle_length_m > table.last_zone_end_m[slot]


def follower_speed_cap(
    distance_m: float, speed_mps: float, dt_s: float, margin_m: float,
    brake_mps2: float = MAX_BRAKE_MPS2,
) -> float:
    """The highest speed after the next step that leaves a vehicle ``distance_m`` before its hold
    point, now at ``speed_mps``, able to stop ``margin_m`` short of it with braking ``b``.

    Why: a lane's follower is SUMO-driven until it takes the slot; capped this way it never
    takes the slot committed (:func:`decide`, rule 3), so it is always taken over. From
    ``d - (v + v') dt / 2 - v'^2 / (2 b) >= m``: ``v' <= -b dt / 2 + sqrt((b dt / 2)^2 +
    2 b (d - v dt / 2 - m))`` (0 when the root's argument is negative)."""
    half = 0.5 * brake_mps2 * dt_s
    room = distance_m - 0.5 * speed_mps * dt_s - margin_m
    if room <= 0.0:
        return 0.0
    return max(0.0, -half + math.sqrt(half * half + 2.0 * brake_mps2 * room))
