"""The road side: the rule that keeps conflicting movements apart at the junction, one class
per rule, chosen by ``road_side`` (:data:`ROAD_SIDES`).

After every step the environment hands the road side what its slot vehicles sense
(:meth:`RoadSide.decide`); the road side takes vehicles over from SUMO, holds or grants them and
returns the junction state (each slot's obstacle, what the V2X observation reads) and the slots
SUMO still drives. The pure decisions live in :mod:`cav_core.zones` (the zone rule),
:mod:`cav_core.shield` (the box rule) and :mod:`cav_core.takeover`; this module keeps their
state between steps and applies them to SUMO.

- :class:`NoRoadSide` (``none``): the paper's setting, the paper's masks only; it speaks no
  junction state.
- :class:`BoxRoadSide` (``box``): the whole junction is held for every movement that conflicts
  with a vehicle inside it, the conflicts read from the junction's geometry.
- :class:`ConservativeRoadSide` (``conservative``): the box rule with every pair of movements
  from different arms but opposite throughs in conflict (an ablation).
- :class:`ZoneRoadSide` (``zones``): only the conflict zones where two paths meet are reserved,
  in an order of commitment; followers are capped so that a lane's queue crosses as a platoon.
- :class:`FreeRoadSide` (``free``): the zone road side with an empty table: it holds nobody, a
  bound for diagnostics (conflicting vehicles drive through each other).

A new rule is a subclass of :class:`RoadSide` and one line of :data:`ROAD_SIDE_CLASSES`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from cav_core.layout import SLOTS
from cav_core.masks import MAX_BRAKE_MPS2
from cav_core.observe import SlotObserver
from cav_core.shield import CONFLICTS, JunctionState, junction_state
from cav_core.takeover import take_over
from cav_core.zones import (
    CANDIDATE,
    FOLLOWER,
    MAX_HOLD_S,
    POLICY,
    RELEASED,
    SUMO,
    Participant,
    ZoneDecision,
    ZoneTable,
    cleared_all,
    decide,
    follower_speed_cap,
)
from sim_bridge.config import ROAD_SIDES, EnvConfig
from sim_bridge.conflicts import junction_conflicts, junction_geometry
from sim_bridge.obs_rows import Sensed
from sim_bridge.scenario import ScenarioFiles
from sim_bridge.sumo_sim import (
    DEFAULT_SPEED_MODE,
    FOLLOWING_SPEED_MODE,
    ODOMETER,
    SPEED,
    SumoSimulation,
)

FOLLOWER_MARGIN_M = 0.5
"""How far short of its hold point a held follower must always be able to stop
(:func:`cav_core.zones.follower_speed_cap`)."""


@dataclass(frozen=True)
class RoadSideContext:
    """What a road side is built from: the run's configuration, its generated files, the SUMO
    adapter it commands, and the slots' observer (for stop-line distances)."""

    config: EnvConfig
    files: ScenarioFiles
    sim: SumoSimulation
    observer: SlotObserver

    @property
    def policy_driven(self) -> bool:
        return self.config.cav_driver == "policy"

    @property
    def overpass(self) -> bool:
        return self.config.scenario.junction_type == "overpass"


class RoadSide:
    """The base of every rule. Per episode: :meth:`reset`; per step, after the slots are
    assigned: :meth:`queue` (the vehicles of the incoming lanes), :meth:`decide`; whenever a slot
    vehicle reaches its exit edge: :meth:`release`."""

    name: ClassVar[str]
    holds: ClassVar[bool] = True
    """Whether the rule holds slot vehicles: SUMO drives a newcomer until the rule takes it over,
    the mask's stopping rule keeps every CAV able to stop short of its obstacle, and the
    fallback takes an action of the mask."""
    wants_queue: ClassVar[bool] = False
    """Whether :meth:`queue` needs the vehicles behind the slot vehicles."""

    def __init__(self, context: RoadSideContext) -> None:
        self.context = context
        self.sim = context.sim
        self.n_agents = context.config.n_agents
        self.clearing: dict[str, int] = {}
        """Released vehicles whose rear is still inside the junction -> their origin slot."""

    def reset(self) -> None:
        """Forget the last episode (the simulation has just been started)."""
        self.clearing = {}

    def release(self, vid: str, slot: int) -> None:
        """Hand ``vid`` (of ``slot``), which reached its exit edge, back to SUMO."""
        self.clearing[vid] = slot
        self.sim.release_control(vid, self.context.policy_driven)

    def queue(self, queued: Sequence[tuple[str, int, float]], holders: Sequence[str | None],
              holder_route_m: Sequence[float]) -> None:
        """The vehicles of the incoming lanes after the slots were assigned, ``(vid, slot, route
        position)``, each slot's vehicle and its route position (``-inf``: empty slot). Called
        only for a rule that :attr:`wants_queue`."""

    def decide(self, sensed: Sequence[Sensed | None], driven: dict[str, None],
               controlled: dict[str, None]) -> tuple[JunctionState | None, list[int]]:
        """The rule on the state after a step: returns the junction state (``None``: no road
        side speaks) and the occupied slots SUMO still drives (sorted). Vehicles it takes over
        are commanded and added to ``driven``; ``controlled`` are the slot vehicles."""
        del sensed, driven, controlled
        return None, []

    @property
    def zone_decision(self) -> ZoneDecision | None:
        """The zone rule's decision after the last step (``None`` for other rules)."""
        return None


class BoxRoadSide(RoadSide):
    """The box rule (:mod:`cav_core.shield`): a slot vehicle may enter the junction only when
    no conflicting movement is inside it; the conflicts come from the junction's geometry (none
    at an overpass). Vehicles are taken over from SUMO when :mod:`cav_core.takeover` admits
    them."""

    name = "box"

    def __init__(self, context: RoadSideContext) -> None:
        super().__init__(context)
        no_conflicts: tuple[frozenset[int], ...] = (frozenset(),) * self.n_agents
        self.conflicts = no_conflicts if context.overpass else self._conflict_table()
        """The movements each slot's conflicts with (none at an overpass)."""
        config = context.config
        self._clear_at_m = (
            context.files.junction_entry_m + config.scenario.vehicle_length_m + 0.5
        )
        """A released vehicle has left the junction once its front is this far from the centre
        along either axis (a vehicle length plus 0.5 m beyond the junction's edge)."""

    def _conflict_table(self) -> tuple[frozenset[int], ...]:
        """The rule's conflict table at a junction (not an overpass)."""
        return junction_conflicts(
            self.context.files.net, vehicle_length_m=self.context.config.scenario.vehicle_length_m
        )

    def release(self, vid: str, slot: int) -> None:
        self.clearing[vid] = slot
        self.sim.release_control(vid, self.context.policy_driven, track_position=True)

    def clearing_slots(self) -> list[int]:
        """Origin slots of released vehicles still in the junction; forgets those that left."""
        raw = self.sim.raw
        clear_at = self._clear_at_m
        for vid in list(self.clearing):
            if vid not in raw:
                del self.clearing[vid]
                continue
            x, y = self.sim.position(vid)
            if max(abs(x), abs(y)) >= clear_at:
                del self.clearing[vid]
                self.sim.untrack(vid)
        return list(self.clearing.values())

    def decide(self, sensed: Sequence[Sensed | None], driven: dict[str, None],
               controlled: dict[str, None]) -> tuple[JunctionState | None, list[int]]:
        del controlled
        observer = self.context.observer
        stop_lines = [
            observer.stop_line_distance_m(slot, v[1], v[2]) if v is not None else math.inf
            for slot, v in enumerate(sensed)
        ]
        occupied = [v is not None for v in sensed]
        speeds = [v[5] if v is not None else 0.0 for v in sensed]
        clearing = self.clearing_slots()
        deferred: list[int] = []
        if self.holds and any(v is not None and v[0] not in driven for v in sensed):
            admitted = take_over(
                occupied, [v is not None and v[0] in driven for v in sensed], stop_lines,
                speeds, clearing, self.conflicts,
            )
            for slot, v in enumerate(sensed):
                if v is None or v[0] in driven:
                    continue
                if admitted[slot]:
                    self.sim.command_control(v[0])
                    driven[v[0]] = None
                else:
                    deferred.append(slot)
        junction = junction_state(
            occupied, stop_lines, speeds, clearing, conflicts=self.conflicts,
            sumo_driven=deferred,
        )
        return junction, deferred


class ConservativeRoadSide(BoxRoadSide):
    """The box rule with the conservative layout rule's conflicts
    (:data:`cav_core.shield.CONFLICTS`: every pair from different arms but opposite throughs)."""

    name = "conservative"

    def _conflict_table(self) -> tuple[frozenset[int], ...]:
        return CONFLICTS


class NoRoadSide(RoadSide):
    """No road side (the paper's setting): nobody is held, the masks are the paper's, and no
    junction state is spoken (``obs=v2x`` is refused with it: :class:`sim_bridge.config.EnvConfig`).
    A vehicle that reaches its exit edge goes straight back to SUMO."""

    name = "none"
    holds = False

    def release(self, vid: str, slot: int) -> None:
        del slot
        self.sim.release_control(vid, self.context.policy_driven)


class ZoneRoadSide(RoadSide):
    """The zone rule of :mod:`cav_core.zones`: takes vehicles over, reserves the conflict zones
    in an order of commitment, caps the followers and marks the slot vehicles to release.

    Arc positions come from SUMO's odometer (route position minus the incoming lane's length),
    for slot vehicles, released ones and followers alike."""

    name = "zones"
    wants_queue = True

    def __init__(self, context: RoadSideContext) -> None:
        super().__init__(context)
        config = context.config
        self.table = self._zone_table()
        v_max, dt = config.scenario.speed_limit_mps, config.step_length_s
        self._follower_horizon_m = v_max ** 2 / (2.0 * MAX_BRAKE_MPS2) + 2.0 * v_max * dt + (
            FOLLOWER_MARGIN_M
        )
        """Beyond this distance to its hold point a follower can stop there whatever its speed:
        the rule need not consider it."""
        self.approach_m: list[float] = []
        """Length of each slot's incoming lane: where its arc coordinate is 0 (read at the first
        reset)."""
        self._order: tuple[str, ...] = ()
        """The rule's order after the last step (its next ``previous_order``)."""
        self._followers: list[tuple[str, int, float]] = []
        """Vehicles behind a slot vehicle that the rule grants or holds: ``(vid, slot, route
        position)``, those within the follower horizon of their hold point or past it."""
        self._holder_route_m: list[float] = []
        """Route position of each slot's vehicle (set with the slots)."""
        self._capped: dict[str, float] = {}
        """Held followers whose speed the rule caps -> the cap in force."""
        self._following: set[str] = set()
        """Followers switched to car-following only (no junction right of way)."""
        self._held_steps: dict[str, int] = {}
        """Participants held before their hold point -> for how many steps in a row."""
        self._decision: ZoneDecision | None = None

    def _zone_table(self) -> ZoneTable:
        length_m = self.context.config.scenario.vehicle_length_m
        if self.context.overpass:
            return ZoneTable.without_conflicts(self.n_agents, length_m)
        return ZoneTable(junction_geometry(self.context.files.net, vehicle_length_m=length_m).zones,
                         length_m)

    @property
    def zone_decision(self) -> ZoneDecision | None:
        return self._decision

    def reset(self) -> None:
        super().reset()
        self._order = ()
        self._followers = []
        self._capped = {}
        self._following = set()
        self._held_steps = {}
        self._decision = None
        if not self.approach_m:
            self.approach_m = [
                self.sim.lane_length(SLOTS[slot].in_lane) for slot in range(self.n_agents)
            ]

    def release(self, vid: str, slot: int) -> None:
        self.clearing[vid] = slot
        self.sim.release_control(vid, self.context.policy_driven,
                                 speed_mode=FOLLOWING_SPEED_MODE)

    def queue(self, queued: Sequence[tuple[str, int, float]], holders: Sequence[str | None],
              holder_route_m: Sequence[float]) -> None:
        hold, approach = self.table.hold_point_m, self.approach_m
        horizon = self._follower_horizon_m
        self._followers = [
            (vid, slot, route_pos) for vid, slot, route_pos in queued
            if vid != holders[slot] and hold[slot] - (route_pos - approach[slot]) < horizon
        ]
        self._holder_route_m = list(holder_route_m)

    def decide(self, sensed: Sequence[Sensed | None], driven: dict[str, None],
               controlled: dict[str, None]) -> tuple[JunctionState | None, list[int]]:
        participants = self._participants(sensed, driven)
        dt = self.context.config.step_length_s
        overdue = [vid for vid, steps in self._held_steps.items() if steps * dt >= MAX_HOLD_S]
        decision = decide(participants, self.table, self._order, overdue=overdue,
                          v_max_mps=self.context.config.scenario.speed_limit_mps)
        self._held_steps = {
            p.vid: self._held_steps.get(p.vid, 0) + 1 for p in participants
            if p.vid in decision.held
        }
        self._order = decision.order
        self._decision = decision
        junction, deferred = self._apply(decision, participants, sensed, driven)
        self._cap_followers(decision, controlled)
        return junction, deferred

    def _participants(self, sensed: Sequence[Sensed | None],
                      driven: dict[str, None]) -> list[Participant]:
        """Slot vehicles, released vehicles still in a zone and followers near their hold
        point, as the rule's participants (released ones that cleared every zone are
        forgotten)."""
        raw = self.sim.raw
        offsets = self.sim.route_offset_m
        approach = self.approach_m
        participants: list[Participant] = []
        holder_route = self._holder_route_m
        for slot, v in enumerate(sensed):
            if v is None:
                continue
            vid = v[0]
            front = holder_route[slot] - approach[slot]
            participants.append(
                Participant(vid, slot, front, v[5], POLICY if vid in driven else CANDIDATE)
            )
        for vid, slot in list(self.clearing.items()):
            r = raw.get(vid)
            front = offsets[vid] + r[ODOMETER] - approach[slot] if r is not None else 0.0
            if r is None or cleared_all(self.table, slot, front):
                del self.clearing[vid]
                continue
            participants.append(Participant(vid, slot, front, r[SPEED], RELEASED))
        previous = set(self._order)
        hold = self.table.hold_point_m
        for vid, slot, route_pos in self._followers:
            front = route_pos - approach[slot]
            # One past its hold point that the rule never had (a queue spilled into the junction
            # before a warm start) is SUMO's to resolve.
            driver = SUMO if front > hold[slot] and vid not in previous else FOLLOWER
            participants.append(Participant(vid, slot, front, raw[vid][SPEED], driver))
        return participants

    def _apply(self, decision: ZoneDecision, participants: Sequence[Participant],
               sensed: Sequence[Sensed | None],
               driven: dict[str, None]) -> tuple[JunctionState, list[int]]:
        """Take over, hand back and describe the slot vehicles as the decision says."""
        n = self.n_agents
        obstacles = [math.inf] * n
        granted = [False] * n
        inside = [False] * n
        rank = [-1] * n
        waiting = [0] * n
        wait_s = [0.0] * n
        deferred: list[int] = []
        slot_of = {v[0]: slot for slot, v in enumerate(sensed) if v is not None}
        place = 0
        for vid in decision.order:
            found = slot_of.get(vid)
            if found is None:
                continue
            rank[found] = place
            place += 1
        for p in participants:
            if p.driver == RELEASED or p.vid not in slot_of:
                continue
            vid, slot = p.vid, p.slot
            if vid in decision.taken_over:
                self.sim.command_control(vid)
                driven[vid] = None
            if vid in decision.deferred:
                if vid in self._following:  # SUMO drives it with its junction checks again
                    self.sim.set_speed_mode(vid, DEFAULT_SPEED_MODE)
                    self._following.discard(vid)
                deferred.append(slot)
                inside[slot] = True
                continue
            obstacles[slot] = decision.obstacle_m[vid]
            waiting[slot] = decision.waiting_for[vid]
            wait_s[slot] = decision.wait_s.get(vid, 0.0)
            inside[slot] = vid in decision.committed
            granted[slot] = not inside[slot] and vid in decision.clear
        deferred.sort()
        return JunctionState(obstacles, granted, inside, rank, waiting, wait_s), deferred

    def _cap_followers(self, decision: ZoneDecision, controlled: dict[str, None]) -> None:
        """Apply the rule to the followers: a held one is capped so that it can always stop short
        of its hold point (it then never reaches it ungranted); a granted one drives on behind
        its leader with car-following only, so a lane's queue crosses as a platoon."""
        raw = self.sim.raw
        dt = self.context.config.step_length_s
        capped, following = self._capped, self._following
        for vid in [v for v in capped if v not in raw or v in controlled]:
            del capped[vid]  # gone, or now a slot vehicle (its type, and cap, were replaced)
        following.intersection_update(raw)
        for vid, _, _ in self._followers:
            obstacle = decision.obstacle_m.get(vid)
            if obstacle is None:
                continue  # SUMO's to resolve (it was inside before the rule saw it)
            if vid not in following:
                self.sim.set_speed_mode(vid, FOLLOWING_SPEED_MODE)
                following.add(vid)
            if obstacle == math.inf:  # granted: drive on behind its leader
                if vid in capped:
                    self.sim.cap_speed(vid, None)
                    del capped[vid]
                continue
            cap = follower_speed_cap(obstacle, raw[vid][SPEED], dt, FOLLOWER_MARGIN_M)
            if capped.get(vid) != cap:
                self.sim.cap_speed(vid, cap)
                capped[vid] = cap


class FreeRoadSide(ZoneRoadSide):
    """The zone road side with an empty conflict table: no movement conflicts with another, so
    it holds nobody. A bound for diagnostics (``scripts/warm-state-bound.py``), not a safe rule:
    at a real junction conflicting vehicles drive through each other."""

    name = "free"

    def _zone_table(self) -> ZoneTable:
        return ZoneTable.without_conflicts(self.n_agents,
                                           self.context.config.scenario.vehicle_length_m)


ROAD_SIDE_CLASSES: dict[str, type[RoadSide]] = {
    "zones": ZoneRoadSide,
    "box": BoxRoadSide,
    "conservative": ConservativeRoadSide,
    "none": NoRoadSide,
    "free": FreeRoadSide,
}
"""``road_side`` -> its rule (:data:`sim_bridge.config.ROAD_SIDES` names the same)."""
assert tuple(ROAD_SIDE_CLASSES) == ROAD_SIDES


def build_road_side(context: RoadSideContext) -> RoadSide:
    """The road side of a run: ``road_side``'s rule, or none when SUMO drives the CAVs (its own
    junction decides then)."""
    name = context.config.road_side if context.policy_driven else "none"
    return ROAD_SIDE_CLASSES[name](context)
