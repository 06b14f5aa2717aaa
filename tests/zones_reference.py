"""The zone rule's decision as it was written before it was made fast (issue 30), kept verbatim
as the reference that :func:`cav_core.zones.decide` must equal on random states
(``tests/test_zones_fast.py``)."""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

from cav_core.masks import MAX_BRAKE_MPS2, stopping_slack_m
from cav_core.takeover import COMMIT_TOLERANCE_M
from cav_core.zones import (
    CANDIDATE,
    DRIVERS,
    FOLLOW_LEAD_S,
    FOLLOWER,
    MAX_WAIT_S,
    POLICY,
    RELEASED,
    SUMO,
    Participant,
    ZoneDecision,
    ZoneTable,
    time_to_cover,
)


def reference_decide(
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
    """
    length = table.vehicle_length_m
    zones = table.zones
    hold = table.hold_point_m
    n = table.n_slots
    seen: set[str] = set()
    for p in participants:
        if p.vid in seen:
            raise ValueError(f"participant {p.vid!r} listed twice")
        seen.add(p.vid)
        if not 0 <= p.slot < n or p.driver not in DRIVERS:
            raise ValueError(f"participant {p!r}: slot out of range or unknown driver")
        if p.speed_mps != p.speed_mps or p.front_m != p.front_m:
            raise ValueError(f"participant {p.vid!r}: NaN position or speed")

    def slack(p: Participant) -> float:
        return stopping_slack_m(hold[p.slot] - p.front_m, p.speed_mps, brake_mps2)

    def is_committed(p: Participant) -> bool:
        if p.driver == SUMO or p.driver == RELEASED:
            return True
        if p.front_m > hold[p.slot]:
            return True
        return p.speed_mps > 0.0 and slack(p) < COMMIT_TOLERANCE_M

    previous = {vid: k for k, vid in enumerate(previous_order)}
    committed = [p for p in participants if is_committed(p)]
    free = [p for p in participants if not is_committed(p)]
    committed.sort(key=lambda p: (previous.get(p.vid, math.inf), slack(p), p.slot))
    free.sort(key=lambda p: (p.vid not in overdue, slack(p), p.slot))

    def uncleared(q: Participant, p_slot: int) -> bool:
        zone = zones[q.slot][p_slot]
        return zone is not None and q.front_m - length <= zone[1]

    def _remaining(q: Participant, p_slot: int) -> float:
        """How far ``q`` still has to go to clear its zone with ``p_slot`` (m, >= 0)."""
        zone = zones[q.slot][p_slot]
        return 0.0 if zone is None else max(0.0, zone[1] + length - q.front_m)

    def occupying(q: Participant, p_slot: int) -> bool:
        zone = zones[q.slot][p_slot]
        return zone is not None and q.front_m >= zone[0] and q.front_m - length <= zone[1]

    # Rule 3 for committed candidates, in order: each is checked against those before it.
    placed: list[Participant] = []
    taken_over: set[str] = set()
    deferred: set[str] = set()
    for p in committed:
        if p.driver == CANDIDATE:
            safe = True
            for q in placed:
                if not uncleared(q, p.slot):
                    continue
                start = zones[p.slot][q.slot][0]  # type: ignore[index]
                if stopping_slack_m(start - p.front_m, p.speed_mps, brake_mps2) < (
                    COMMIT_TOLERANCE_M
                ):
                    safe = False
                    break
            if safe:
                taken_over.add(p.vid)
                p = Participant(p.vid, p.slot, p.front_m, p.speed_mps, POLICY)
            else:
                deferred.add(p.vid)
                p = Participant(p.vid, p.slot, p.front_m, p.speed_mps, SUMO)
        elif p.driver == SUMO:
            deferred.add(p.vid)
        placed.append(p)
    for p in free:
        if p.driver == CANDIDATE:
            taken_over.add(p.vid)
            p = Participant(p.vid, p.slot, p.front_m, p.speed_mps, POLICY)
        placed.append(p)

    # Rule 2: obstacles of the policy-driven participants. ``active``: those that may be in
    # their zones (committed ones, and those granted this step), in order.
    committed_ids = {p.vid for p in committed}
    obstacle: dict[str, float] = {}
    blocker: dict[str, str] = {}
    wait: dict[str, float] = {}
    waiting_for: dict[str, int] = {}
    clear: set[str] = set()
    held: set[str] = set()
    active: list[Participant] = []
    for k, p in enumerate(placed):
        if p.driver != POLICY and p.driver != FOLLOWER:
            active.append(p)
            continue
        inside = p.vid in committed_ids
        row = zones[p.slot]
        holders: list[tuple[float, Participant]] = []  # (zone start on p's path, holder)
        for q in active:
            zone = row[q.slot]
            if zone is not None and uncleared(q, p.slot):
                holders.append((zone[0], q))
        for q in placed[k + 1:]:
            zone = row[q.slot]
            if zone is not None and occupying(q, p.slot):
                holders.append((zone[0], q))
        waiting_for[p.vid] = len(holders)
        if not holders:
            obstacle[p.vid] = math.inf
            clear.add(p.vid)
            active.append(p)
            continue
        if inside:
            # Only from states the rule did not build: wait at the first held zone not yet
            # entered (none: drive on and clear the ones it is in).
            ahead = [(start, q) for start, q in holders if start > p.front_m]
            start, holder = min(ahead, key=lambda e: e[0]) if ahead else (math.inf, None)
            obstacle[p.vid] = start - p.front_m
            active.append(p)
        elif all(
            (q.vid in clear and q.vid in committed_ids) or q.driver == RELEASED
            for _, q in holders
        ) and (
            max(_remaining(q, p.slot) / max(q.speed_mps, 1.0) for _, q in holders)
            <= time_to_cover(min(start for start, _ in holders) - p.front_m, p.speed_mps,
                             v_max_mps=v_max_mps) + FOLLOW_LEAD_S
        ):
            # Every holder drives through without waiting: p may follow up to the first of
            # their zones on its path, which each holder leaves for good.
            start, holder = min(holders, key=lambda e: e[0])
            obstacle[p.vid] = start - p.front_m
            active.append(p)
        else:
            held.add(p.vid)
            obstacle[p.vid] = hold[p.slot] - p.front_m
            holder = max(holders, key=lambda e: _remaining(e[1], p.slot))[1]
            if p.vid in overdue:
                active.append(p)  # it has waited long enough: it reserves its zones
        if holder is not None:
            blocker[p.vid] = holder.vid
            wait[p.vid] = min(
                MAX_WAIT_S, _remaining(holder, p.slot) / max(holder.speed_mps, 1.0)
            )
    return ZoneDecision(
        order=tuple(p.vid for p in placed),
        committed=frozenset(p.vid for p in committed),
        obstacle_m=obstacle,
        blocker=blocker,
        wait_s=wait,
        waiting_for=waiting_for,
        taken_over=frozenset(taken_over),
        deferred=frozenset(deferred),
        clear=frozenset(clear),
        held=frozenset(held),
    )
