"""The zone road side's rule (cav_core.zones) as pure code: order, obstacles, take-over, and the
safety and deadlock properties on a kinematic model of the junction (no SUMO)."""

from __future__ import annotations

import math
import random

import pytest

from cav_core.kinematics import next_speed, step_distance
from cav_core.masks import MAX_BRAKE_MPS2, mask_row
from cav_core.zones import (
    CANDIDATE,
    MAX_HOLD_S,
    POLICY,
    RELEASED,
    SUMO,
    Participant,
    ZoneTable,
    cleared_all,
    decide,
    follower_speed_cap,
)
from msgs_schema.actions import ACCELERATIONS_MPS2

LENGTH = 5.0
DT, V_MAX, MIN_GAP, MARGIN = 0.1, 15.0, 5.0, 1.0


def crossing_table() -> ZoneTable:
    """Four movements 0..3, each conflicting with its two neighbours (a ring: the shape of the
    cyclic waits that deadlock a naive zone rule), zones a few metres long inside a 20 m box;
    movements 0 and 2 (and 1 and 3) are compatible."""
    n = 4
    zones: list[list[tuple[float, float] | None]] = [[None] * n for _ in range(n)]
    for i in range(n):
        for j, (a, b) in (((i + 1) % n, (12.0, 16.0)), ((i - 1) % n, (4.0, 8.0))):
            zones[i][j] = (a, b)
    return ZoneTable(tuple(tuple(row) for row in zones), LENGTH)


def test_table_checks_and_derived_points() -> None:
    table = crossing_table()
    assert table.hold_point_m == (0.0,) * 4
    assert table.last_zone_end_m == (16.0,) * 4
    assert cleared_all(table, 0, 21.01) and not cleared_all(table, 0, 21.0)
    with pytest.raises(ValueError, match="both be set"):
        ZoneTable(((None, (1.0, 2.0)), (None, None)), LENGTH)
    with pytest.raises(ValueError, match="start after end"):
        ZoneTable(((None, (3.0, 2.0)), ((1.0, 2.0), None)), LENGTH)
    early = ZoneTable(((None, (-2.0, 2.0)), ((1.0, 2.0), None)), LENGTH)
    assert early.hold_point_m == (-2.0, 0.0)
    assert ZoneTable.without_conflicts(8, LENGTH).hold_point_m == (0.0,) * 8


def test_committed_vehicle_keeps_priority_and_the_other_waits_at_its_zone() -> None:
    table = crossing_table()
    inside = Participant("a", 0, 2.0, 10.0, POLICY)  # past its hold point: committed
    approaching = Participant("b", 1, -3.0, 0.0, POLICY)  # at rest before its line
    decision = decide([approaching, inside], table)
    assert decision.order == ("a", "b")
    assert decision.committed == {"a"}
    # b's zone with a starts 4 m past b's line: b may roll into the box and wait there.
    assert decision.obstacle_m == {"a": math.inf, "b": pytest.approx(7.0)}
    assert decision.blocker == {"b": "a"}
    assert decision.clear == {"a"}
    # Once a has cleared its zone with b (rear past 16 m), b is free.
    later = decide([approaching, Participant("a", 0, 21.5, 10.0, POLICY)], table, decision.order)
    assert later.obstacle_m["b"] == math.inf and later.clear == {"a", "b"}


def test_order_of_committed_vehicles_never_changes_and_free_ones_go_by_urgency() -> None:
    table = crossing_table()
    first = [
        Participant("slow", 0, -40.0, 2.0, POLICY),
        Participant("fast", 1, -20.0, 14.0, POLICY),
    ]
    decision = decide(first, table)
    assert decision.order == ("fast", "slow")  # smaller stopping slack first
    assert decision.committed == {"fast"}  # 14^2/7 = 28 m > 20 m: cannot stop before its line
    # Now "slow" is more urgent than a new committed vehicle would be, but the committed keep
    # their order and a newcomer that is committed comes after them.
    second = [
        Participant("fast", 1, -18.6, 14.0, POLICY),
        Participant("slow", 0, -39.8, 2.0, POLICY),
        Participant("new", 2, 1.0, 5.0, CANDIDATE),
    ]
    decision = decide(second, table, decision.order)
    assert decision.order == ("fast", "new", "slow")


def test_committed_candidate_is_taken_over_only_if_it_can_stop_short_of_earlier_zones() -> None:
    table = crossing_table()
    holder = Participant("h", 0, 1.0, 8.0, POLICY)
    # Slot 1 candidate 2 m before its line at 10 m/s: cannot stop before its zone with slot 0
    # (which starts 4 m past its line): 6 m < 100/7 m.
    fast = Participant("c", 1, -2.0, 10.0, CANDIDATE)
    decision = decide([holder, fast], table, ("h",))
    assert decision.deferred == {"c"} and not decision.taken_over
    assert "c" not in decision.obstacle_m
    # At 6 m/s it can (6 m > 36/7 m): taken over and held at that zone.
    slow = Participant("c", 1, -2.0, 6.0, CANDIDATE)
    decision = decide([holder, slow], table, ("h",))
    assert decision.taken_over == {"c"} and decision.obstacle_m["c"] == pytest.approx(6.0)
    # A candidate that is not committed is always taken over.
    far = Participant("c", 1, -60.0, 10.0, CANDIDATE)
    assert decide([holder, far], table, ("h",)).taken_over == {"c"}


def test_released_and_deferred_vehicles_hold_their_zones_without_obstacles() -> None:
    table = crossing_table()
    released = Participant("r", 0, 6.0, 9.0, RELEASED)
    deferred = Participant("d", 2, 3.0, 4.0, SUMO)
    cav = Participant("p", 1, -10.0, 5.0, POLICY)
    decision = decide([cav, released, deferred], table, ("r", "d"))
    assert decision.order[:2] == ("r", "d")
    assert decision.deferred == {"d"}
    assert set(decision.obstacle_m) == {"p"}
    # p conflicts with both 0 and 2; SUMO may stop the deferred one anywhere, so p is held at
    # its line (not let into the junction up to a zone).
    assert decision.obstacle_m["p"] == pytest.approx(10.0)
    assert decision.waiting_for["p"] == 2 and decision.held == {"p"}
    # With only the released vehicle (it drives through) p may follow up to their zone.
    decision = decide([cav, released], table, ("r",))
    assert decision.obstacle_m["p"] == pytest.approx(14.0) and not decision.held


def test_held_vehicles_block_nobody_until_overdue() -> None:
    table = crossing_table()
    inside = Participant("a", 0, 2.0, 10.0, SUMO)  # deferred: SUMO may stop it anywhere
    waiting = Participant("w", 1, -1.0, 0.0, POLICY)  # conflicts with 0 and 2
    approaching = Participant("g", 2, -40.0, 5.0, POLICY)
    decision = decide([inside, waiting, approaching], table)
    assert decision.order == ("a", "w", "g")
    assert decision.held == {"w"} and decision.obstacle_m["w"] == pytest.approx(1.0)
    # g (slot 2) conflicts with w (slot 1) but a held vehicle blocks nobody: g is granted.
    assert decision.obstacle_m["g"] == math.inf and "g" in decision.clear
    # Once w is overdue it goes first among those that can stop and reserves its zones.
    decision = decide([inside, waiting, approaching], table, overdue={"w"})
    assert "g" in decision.held and decision.blocker["g"] == "w"
    # A more urgent vehicle than an overdue one still comes after it.
    urgent = Participant("u", 3, -20.0, 9.0, POLICY)
    order = decide([inside, waiting, urgent], table, overdue={"w"}).order
    assert order.index("w") < order.index("u")


def test_follower_cap_keeps_the_follower_able_to_stop() -> None:
    for distance in (0.3, 1.0, 5.0, 20.0, 60.0):
        for speed in (0.0, 3.0, 9.0, 15.0):
            cap = follower_speed_cap(distance, speed, DT, 0.5)
            assert cap >= 0.0
            if cap > 0.0:
                after = distance - 0.5 * (speed + cap) * DT
                assert after - cap * cap / (2 * MAX_BRAKE_MPS2) >= 0.5 - 1e-9
    assert follower_speed_cap(0.4, 0.0, DT, 0.5) == 0.0


def test_bad_input_is_refused() -> None:
    table = crossing_table()
    with pytest.raises(ValueError, match="twice"):
        decide([Participant("a", 0, 0.0, 0.0, POLICY)] * 2, table)
    with pytest.raises(ValueError, match="slot out of range"):
        decide([Participant("a", 9, 0.0, 0.0, POLICY)], table)
    with pytest.raises(ValueError, match="NaN"):
        decide([Participant("a", 0, math.nan, 0.0, POLICY)], table)


# ----------------------------------------------------------------------------- properties
class KinematicJunction:
    """Vehicles on the table's movements, one lane per movement, driven by the module's rule
    under the real action mask (rules 1-5, obstacle = the zone obstacle or the leader), with the
    paper's kinematics; a vehicle is released (constant speed, no control) once it is committed
    and clear, like the environment's early slot passing, and leaves once it has cleared every
    zone. Arrivals come at random times and speeds, from far enough to stop."""

    def __init__(self, table: ZoneTable, seed: int, rate_per_step: float, policy: str) -> None:
        self.table = table
        self.rng = random.Random(seed)
        self.rate = rate_per_step
        self.policy = policy
        self.front: dict[str, float] = {}
        self.speed: dict[str, float] = {}
        self.slot: dict[str, int] = {}
        self.released: set[str] = set()
        self.lanes: list[list[str]] = [[] for _ in range(table.n_slots)]
        self.order: tuple[str, ...] = ()
        self.held_steps: dict[str, int] = {}
        self.count = 0
        self.left = 0

    def arrive(self) -> None:
        for slot, lane in enumerate(self.lanes):
            if self.rng.random() >= self.rate or len(lane) >= 6:
                continue  # at most 6 queued: a saturated lane, not an endless one
            back = self.front[lane[-1]] - LENGTH - 15.0 if lane else -60.0
            start = min(-60.0, back)
            vid = f"v{self.count}"
            self.count += 1
            self.front[vid], self.slot[vid] = start, slot
            self.speed[vid] = self.rng.uniform(0.0, 12.0)
            lane.append(vid)

    def step(self) -> None:
        self.arrive()
        heads = [lane[0] for lane in self.lanes if lane]
        participants = [
            Participant(v, self.slot[v], self.front[v], self.speed[v], POLICY) for v in heads
        ] + [
            Participant(v, self.slot[v], self.front[v], self.speed[v], RELEASED)
            for v in sorted(self.released)
        ]
        overdue = [v for v, n in self.held_steps.items() if n * DT >= MAX_HOLD_S]
        decision = decide(participants, self.table, self.order, overdue=overdue)
        self.order = decision.order
        self.held_steps = {v: self.held_steps.get(v, 0) + 1 for v in decision.held}
        moves: dict[str, float] = {}
        for slot, lane in enumerate(self.lanes):
            for k, vid in enumerate(lane):
                leader_gap = math.inf
                if k > 0:
                    leader_gap = self.front[lane[k - 1]] - LENGTH - self.front[vid]
                if k == 0:
                    gap = min(leader_gap, decision.obstacle_m[vid])
                else:  # a follower: always able to stop before its hold point (the env's cap)
                    gap = min(leader_gap, self.table.hold_point_m[slot] - self.front[vid])
                row = mask_row(True, self.speed[vid], gap, DT, V_MAX, MIN_GAP, MARGIN)
                options = [i for i, ok in enumerate(row) if ok]
                if self.policy == "random" and k == 0:
                    action = self.rng.choice(options)
                else:
                    action = max(options, key=lambda i: ACCELERATIONS_MPS2[i])
                accel = ACCELERATIONS_MPS2[action]
                moves[vid] = accel
            if lane and lane[0] in decision.clear and lane[0] in decision.committed:
                self.released.add(lane.pop(0))
        for vid, accel in moves.items():
            self.front[vid] += step_distance(self.speed[vid], accel, DT, V_MAX)
            self.speed[vid] = next_speed(self.speed[vid], accel, DT, V_MAX)
        for vid in list(self.released):
            # Released vehicles drive on (SUMO's car-following, here 2 m/s^2 up to the limit).
            self.front[vid] += step_distance(self.speed[vid], 2.0, DT, V_MAX)
            self.speed[vid] = next_speed(self.speed[vid], 2.0, DT, V_MAX)
            if cleared_all(self.table, self.slot[vid], self.front[vid]):
                self.released.discard(vid)
                self.left += 1

    def in_zone(self, a: str, other_slot: int) -> bool:
        zone = self.table.zones[self.slot[a]][other_slot]
        return zone is not None and self.front[a] >= zone[0] and (
            self.front[a] - LENGTH <= zone[1]
        )

    def touching_pairs(self) -> list[tuple[str, str]]:
        vids = [lane[0] for lane in self.lanes if lane] + sorted(self.released)
        return [
            (a, b)
            for i, a in enumerate(vids)
            for b in vids[i + 1:]
            if self.in_zone(a, self.slot[b]) and self.in_zone(b, self.slot[a])
        ]


@pytest.mark.parametrize("policy", ["random", "accelerate"])
@pytest.mark.parametrize("seed", range(6))
def test_no_two_conflicting_vehicles_are_ever_in_their_zones_together(
    policy: str, seed: int
) -> None:
    world = KinematicJunction(crossing_table(), seed, rate_per_step=0.01, policy=policy)
    for _ in range(3000):
        world.step()
        assert not world.touching_pairs(), world.touching_pairs()
    assert world.left > 0.6 * world.count  # traffic did flow


@pytest.mark.parametrize("seed", range(4))
def test_saturated_ring_of_conflicts_keeps_serving(seed: int) -> None:
    """Demand well above what the ring of conflicts can serve: every lane always has a queue.
    With the greedy policy nobody may wait forever: every lane's head keeps getting through
    (no deadlock, no starvation of a lane)."""
    world = KinematicJunction(crossing_table(), 100 + seed, rate_per_step=0.2, policy="accelerate")
    served_since: list[int] = [0] * 4
    longest_wait = 0
    heads: list[str | None] = [None] * 4
    for _ in range(6000):
        world.step()
        for slot, lane in enumerate(world.lanes):
            head = lane[0] if lane else None
            if head != heads[slot]:
                heads[slot], served_since[slot] = head, 0
            else:
                served_since[slot] += 1
                longest_wait = max(longest_wait, served_since[slot])
        assert not world.touching_pairs()
    assert world.left > 100
    assert longest_wait < 400, longest_wait  # 40 s: a head is always served eventually
