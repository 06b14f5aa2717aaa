"""Thin adapter over libsumo: start or reload a seeded run, read vehicles, command speeds.

Every SUMO call of the project goes through this class, so the environment's logic reads as plain
Python. What is read every step, and why it is split in two:

- every vehicle: road, speed, odometer and fuel rate (slot tracking and the metrics), from one
  context subscription on the junction that covers the whole network (SUMO fills it during the
  step and one Python call fetches it; measured here, as cheap as per-vehicle subscriptions of
  the same variables and far cheaper than getters): :attr:`SumoSimulation.raw`;
- slot vehicles only: leader, position and angle (observations, shield), and released vehicles
  still clearing the junction: position (shield), from per-vehicle subscriptions:
  :attr:`SumoSimulation.tracked`. Reading position and angle for every vehicle cost about as
  much as the rest of the subscription; the lane position is only read at departure.

libsumo holds one simulation per process; a process-wide owner makes a second live instance fail
loudly instead of silently sharing the simulation.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import libsumo
from libsumo import constants as tc

from cav_core.observe import sumo_angle_quaternion
from sim_bridge.scenario import CAV_TYPE, ScenarioFiles

ROAD, SPEED, ODOMETER, FUEL = (
    tc.VAR_ROAD_ID,
    tc.VAR_SPEED,
    tc.VAR_DISTANCE,
    tc.VAR_FUELCONSUMPTION,
)
LANE_POS, POSITION, ANGLE = tc.VAR_LANEPOSITION, tc.VAR_POSITION, tc.VAR_ANGLE
LEADER = tc.VAR_LEADER
_CONTEXT_VARS = (ROAD, SPEED, ODOMETER, FUEL)
"""Read for every vehicle on every step."""
_SLOT_VARS = (LEADER, POSITION, ANGLE)
"""Read for every slot vehicle on every step (the leader up to the lookahead)."""
_CLEARING_VARS = (POSITION,)
"""Read for a released vehicle until the environment stops tracking it (:meth:`untrack`)."""
_JUNCTION = "C"
_CONTEXT_RANGE_M = 1000.0
"""Radius of the context subscription around the junction centre: the whole network."""
DEFAULT_SPEED_MODE = 31
"""SUMO's default speed mode: every safety check on (used whenever SUMO drives a vehicle)."""
FOLLOWING_SPEED_MODE = 0b100111
"""Speed mode 39: safe speed to the leader, acceleration and deceleration bounds, but no
right-of-way at the junction (bit 3 off, bit 5 "disregard right of way within intersections"
on): how a vehicle released by the zone road side crosses (:mod:`cav_core.zones`, rule 4), which
has no earlier conflicting vehicle left to yield to."""
_owner: SumoSimulation | None = None
_started = False


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One slot vehicle after a simulation step (SUMO units: m, m/s, degrees, ml/s, s)."""

    road_id: str
    lane_pos_m: float
    speed_mps: float
    x_m: float
    y_m: float
    angle_deg: float
    """SUMO heading: 0 = north, clockwise."""
    odometer_m: float
    leader: str | None
    front_gap_m: float
    """Head-to-tail distance to ``leader`` (``inf`` without a leader in range)."""


@dataclass(frozen=True)
class CollisionEvent:
    """A collision SUMO detected in the last step."""

    collider: str
    victim: str
    kind: str


class SumoSimulation:
    """One libsumo run of a generated scenario.

    Args:
        files: the generated scenario.
        follower_min_gap_m: ``minGap`` of the vehicles' type, which SUMO subtracts from leader gaps.
        leader_lookahead_m: how far ahead a slot vehicle's leader is searched.
    """

    def __init__(
        self, files: ScenarioFiles, follower_min_gap_m: float, leader_lookahead_m: float
    ) -> None:
        self.files = files
        self.follower_min_gap_m = follower_min_gap_m
        self.leader_lookahead_m = leader_lookahead_m
        self.raw: dict[str, dict[int, Any]] = {}
        """Subscription results of the vehicles on the road after the last step (``ROAD``,
        ``SPEED``, ``ODOMETER``, ``FUEL``), in SUMO's order (sorted by id)."""
        self.tracked: dict[str, dict[int, Any]] = {}
        """Per-vehicle subscription results: ``{LEADER: (id, gap), POSITION: (x, y), ANGLE: a}``
        for slot vehicles, ``{POSITION: (x, y)}`` for released ones still tracked."""
        self._commanded: dict[str, float] = {}
        """Speed last given to ``setSpeed`` per vehicle, while SUMO still applies it."""
        self.departed_lane: dict[str, str] = {}
        """Lane each vehicle departed on (its incoming lane, which fixes its slot)."""
        self.route_offset_m: dict[str, float] = {}
        """Lane position at departure minus odometer: adding the odometer gives the distance from
        the start of the incoming lane, comparable between vehicles of one lane."""
        self._footprints: dict[str, tuple[float, float]] = {}
        self._open = False

    def start(self, seed: int, output_dir: Path | None = None, tag: str = "") -> None:
        """(Re)start the simulation from time 0 with SUMO's random seed ``seed``.

        With ``output_dir``, SUMO writes ``tripinfo``, ``collisions`` and ``summary`` XML files
        there, suffixed with ``tag``; they are complete once the run is reloaded or closed.
        """
        global _owner, _started
        if _owner is not None and _owner is not self:
            raise RuntimeError(
                "libsumo runs one simulation per process and another environment holds it: "
                "close() it first, or use a separate process"
            )
        args = ["-c", str(self.files.sumocfg), "--seed", str(int(seed))]
        if output_dir is not None:
            output_dir = Path(output_dir)
            output_dir.mkdir(parents=True, exist_ok=True)
            args += [
                "--tripinfo-output", str(output_dir / f"tripinfo{tag}.xml"),
                "--tripinfo-output.write-unfinished", "true",
                "--collision-output", str(output_dir / f"collisions{tag}.xml"),
                "--summary-output", str(output_dir / f"summary{tag}.xml"),
            ]
        if _started:
            libsumo.load(args)
        else:
            libsumo.start(["sumo", *args])
            _started = True
        _owner = self
        self._open = True
        libsumo.junction.subscribeContext(
            _JUNCTION, tc.CMD_GET_VEHICLE_VARIABLE, _CONTEXT_RANGE_M, _CONTEXT_VARS
        )
        self.raw = {}
        self.tracked = {}
        self._commanded = {}
        self.departed_lane = {}
        self.route_offset_m = {}
        self._footprints = {}

    def close(self) -> None:
        """End the run (flushing SUMO's output files) and free the process's libsumo slot."""
        global _owner, _started
        if self._open:
            libsumo.close()
            _started = False
            self._open = False
        if _owner is self:
            _owner = None

    @property
    def time_s(self) -> float:
        return libsumo.simulation.getTime()

    def step(self) -> list[CollisionEvent]:
        """Advance one step, refresh :attr:`raw` and return the collisions SUMO detected."""
        libsumo.simulationStep()
        # libsumo's own dict of dicts, kept as is: converting every vehicle every step would cost
        # as much as the step itself.
        raw = self.raw = libsumo.junction.getContextSubscriptionResults(_JUNCTION)
        self.tracked = libsumo.vehicle.getAllSubscriptionResults()
        vehicle = libsumo.vehicle
        for vid in libsumo.simulation.getDepartedIDList():
            self.departed_lane[vid] = vehicle.getLaneID(vid)
            self.route_offset_m[vid] = vehicle.getLanePosition(vid) - raw[vid][ODOMETER]
        return [
            CollisionEvent(c.collider, c.victim, c.type)
            for c in libsumo.simulation.getCollisions()
        ]

    # --------------------------------------------------------------- reading
    def leader(self, vid: str) -> tuple[str | None, float]:
        """Leader of slot vehicle ``vid`` and the head-to-tail distance to it.

        SUMO reports the gap minus the follower's ``minGap``; it is added back here so the value
        is the physical distance from ``vid``'s front bumper to the leader's rear. ``(None, inf)``
        when there is no leader within the lookahead.
        """
        leader, gap = self.tracked[vid][LEADER]
        if leader:
            return leader, gap + self.follower_min_gap_m
        return None, math.inf

    def slot_state(self, vid: str) -> VehicleState:
        """Full record of a slot vehicle (the lane position is read from SUMO now)."""
        r = self.raw[vid]
        t = self.tracked[vid]
        x, y = t[POSITION]
        leader, front_gap = self.leader(vid)
        return VehicleState(
            r[ROAD], libsumo.vehicle.getLanePosition(vid), r[SPEED], x, y, t[ANGLE], r[ODOMETER],
            leader, front_gap,
        )

    def sense(
        self, holders: Sequence[str | None]
    ) -> list[tuple[str, float, float, float, float, float] | None]:
        """What each slot's vehicle senses of itself after a step, ``(vid, x, y, qz, qw, speed)``
        (its odometry: position, yaw quaternion, speed); ``None`` for an empty slot."""
        raw, tracked = self.raw, self.tracked
        sensed: list[tuple[str, float, float, float, float, float] | None] = []
        for vid in holders:
            if vid is None:
                sensed.append(None)
                continue
            t = tracked[vid]
            x, y = t[POSITION]
            qz, qw = sumo_angle_quaternion(t[ANGLE])
            sensed.append((vid, x, y, qz, qw, raw[vid][SPEED]))
        return sensed

    def position(self, vid: str) -> tuple[float, float]:
        """Front-bumper position (m) of a slot vehicle or a tracked released one."""
        return self.tracked[vid][POSITION]

    def pose(self, vid: str) -> dict[str, float]:
        """Position (m), SUMO angle (degrees) and speed (m/s) of any vehicle on the road (read
        from SUMO now: position and angle are subscribed for slot vehicles only)."""
        x, y = libsumo.vehicle.getPosition(vid)
        return {"x": x, "y": y, "angle": libsumo.vehicle.getAngle(vid), "speed": self.speed(vid)}

    def speed(self, vid: str) -> float:
        return self.raw[vid][SPEED]

    def footprint(self, vid: str) -> tuple[float, float]:
        """``(length, width)`` of a vehicle on the road, m (its type's, read once per vehicle and
        episode: types do not change while a vehicle drives)."""
        size = self._footprints.get(vid)
        if size is None:
            size = self._footprints[vid] = (
                libsumo.vehicle.getLength(vid), libsumo.vehicle.getWidth(vid)
            )
        return size

    def road_and_position(self) -> Iterator[tuple[str, str, float]]:
        """``(vehicle id, road id, distance from the start of its incoming lane)`` for every
        vehicle on the road."""
        offsets = self.route_offset_m
        for vid, r in self.raw.items():
            yield vid, r[ROAD], offsets[vid] + r[ODOMETER]

    def speeds(self) -> Iterator[float]:
        return (r[SPEED] for r in self.raw.values())

    def fuel_rates(self) -> Iterator[float]:
        """Fuel rate of every vehicle on the road, ml/s (volumetric fuel is on)."""
        return (r[FUEL] for r in self.raw.values())

    def pending_count(self) -> int:
        """Vehicles whose departure time has come but whom SUMO could not insert yet (their
        lane's entry is occupied)."""
        return len(libsumo.simulation.getPendingVehicles())

    def time_loss(self, vid: str) -> float:
        """SUMO's time loss of ``vid`` so far (s): time lost against its desired speed."""
        return libsumo.vehicle.getTimeLoss(vid)

    # --------------------------------------------------------------- commanding
    def take_control(self, vid: str, policy_driven: bool) -> None:
        """Make ``vid`` a slot vehicle: type ``cav`` (red), no lane changes.

        If ``policy_driven``, its longitudinal motion is handed to us (speed mode 0: no safe-speed,
        acceleration, deceleration or right-of-way checks).
        """
        vehicle = libsumo.vehicle
        vehicle.setType(vid, CAV_TYPE)
        vehicle.setLaneChangeMode(vid, 0)
        if policy_driven:
            vehicle.setSpeedMode(vid, 0)
        vehicle.subscribe(
            vid, _SLOT_VARS, parameters={LEADER: self.leader_lookahead_m}
        )
        self._commanded.pop(vid, None)
        # This step's values are wanted now (read from SUMO, as the subscription would give them).
        found = vehicle.getLeader(vid, self.leader_lookahead_m)
        self.tracked[vid] = {
            LEADER: found if found else ("", -1.0),
            POSITION: vehicle.getPosition(vid),
            ANGLE: vehicle.getAngle(vid),
        }

    def command_control(self, vid: str) -> None:
        """Hand ``vid``'s longitudinal motion to us (speed mode 0): a slot vehicle taken over
        after :meth:`take_control` without ``policy_driven``."""
        libsumo.vehicle.setSpeedMode(vid, 0)

    def release_control(
        self, vid: str, policy_driven: bool, track_position: bool = False,
        speed_mode: int = DEFAULT_SPEED_MODE,
    ) -> None:
        """Give ``vid`` back to SUMO's car-following (``speed_mode``: every safety check on by
        default).

        With ``track_position`` its position stays subscribed (in :attr:`tracked`) until
        :meth:`untrack`: the shield watches released vehicles clear the junction.
        """
        if policy_driven:
            libsumo.vehicle.setSpeed(vid, -1.0)
            libsumo.vehicle.setSpeedMode(vid, speed_mode)
        self._commanded.pop(vid, None)
        if track_position:
            libsumo.vehicle.subscribe(vid, _CLEARING_VARS)
        else:
            libsumo.vehicle.unsubscribe(vid)

    def cap_speed(self, vid: str, speed_mps: float | None) -> None:
        """Keep SUMO-driven ``vid`` at or under ``speed_mps`` (its maximum speed; ``None``: its
        type's own again). SUMO applies it within its deceleration bound."""
        vehicle = libsumo.vehicle
        if speed_mps is None:
            vehicle.setMaxSpeed(vid, libsumo.vehicletype.getMaxSpeed(vehicle.getTypeID(vid)))
        else:
            vehicle.setMaxSpeed(vid, speed_mps)

    def set_speed_mode(self, vid: str, speed_mode: int) -> None:
        """SUMO's speed mode of a vehicle SUMO drives (which of its checks it applies)."""
        libsumo.vehicle.setSpeedMode(vid, speed_mode)

    def lane_length(self, lane_id: str) -> float:
        """Length of a lane of the loaded network (m)."""
        return libsumo.lane.getLength(lane_id)

    def untrack(self, vid: str) -> None:
        """Stop reading the position of released vehicle ``vid`` (it has cleared the junction)."""
        libsumo.vehicle.unsubscribe(vid)

    def release_speed(self, vid: str) -> None:
        """For the next step only, let SUMO drive slot vehicle ``vid`` with every safety check
        on (the fallback); :meth:`resume_control` hands it back afterwards."""
        libsumo.vehicle.setSpeed(vid, -1.0)
        libsumo.vehicle.setSpeedMode(vid, DEFAULT_SPEED_MODE)
        self._commanded.pop(vid, None)

    def resume_control(self, vid: str) -> None:
        """Speed mode 0 again after a fallback step."""
        libsumo.vehicle.setSpeedMode(vid, 0)

    def command_speed(self, vid: str, speed_mps: float) -> None:
        """Speed ``vid`` will have after the next step (ballistic update: exact kinematics).

        SUMO keeps applying a ``setSpeed`` until it is changed, so the call is skipped when the
        speed equals the one already in force (the no-op at a constant speed, rest, the speed
        limit); every other speed command (:meth:`release_speed`, :meth:`release_control`,
        :meth:`hold_speed`, :meth:`take_control`, :meth:`remove`) forgets it. (The environment's
        speeds come from :func:`cav_core.kinematics.next_speed`, never ``-0.0``, so ``==`` is
        identity here.)
        """
        if self._commanded.get(vid) != speed_mps:
            libsumo.vehicle.setSpeed(vid, speed_mps)
            self._commanded[vid] = speed_mps

    def set_current_speed(self, vid: str, speed_mps: float) -> None:
        """Give a vehicle on the road the speed ``speed_mps`` now, as if it had driven at it in
        the last step (SUMO's ``setPreviousSpeed``): the next step starts from it. The cached
        subscription result is updated too, so every reading of this step sees it."""
        libsumo.vehicle.setPreviousSpeed(vid, speed_mps)
        self.raw[vid][SPEED] = speed_mps

    def add_vehicle(
        self, vid: str, edges: tuple[str, ...], lane: int, pos_m: float, speed_mps: float
    ) -> None:
        """Insert a scripted vehicle (type ``hdv``) at the next step: for forced test situations
        and demonstrations. ``edges`` is its route, ``pos_m`` its position on the first edge."""
        route_id = "route_" + "_".join(edges)
        if route_id not in libsumo.route.getIDList():
            libsumo.route.add(route_id, list(edges))
        libsumo.vehicle.add(
            vid,
            route_id,
            typeID="hdv",
            depart="now",
            departLane=str(lane),
            departPos=f"{pos_m}",
            departSpeed=f"{speed_mps}",
        )

    def hold_speed(self, vid: str, speed_mps: float) -> None:
        """Pin a (scripted) vehicle's speed with every check off: a stalled obstacle at 0."""
        libsumo.vehicle.setSpeedMode(vid, 0)
        libsumo.vehicle.setSpeed(vid, speed_mps)
        self._commanded.pop(vid, None)

    def remove(self, vid: str) -> None:
        """Take ``vid`` off the road now (a collided vehicle)."""
        libsumo.vehicle.remove(vid, tc.REMOVE_VAPORIZED)
        self.raw.pop(vid, None)
        self.tracked.pop(vid, None)
        self._commanded.pop(vid, None)
