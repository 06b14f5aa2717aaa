"""Helpers of the junction geometry tests (``test_conflicts``, ``test_zones_geometry``).

libsumo: two vehicles of chosen slots are driven through an otherwise empty junction at a
constant speed with every SUMO check off (speed mode 0, so SUMO's right of way does not stop
them), collisions only warned, so the tests can watch their footprints come as close as the
geometry lets them.

sumolib: :class:`RoutePath` places a footprint at any arc coordinate of a slot's route from the
network as ``sumolib`` reads it, independently of :mod:`sim_bridge.conflicts`, and
:func:`brute_force_fronts` finds by plain sampling the front positions at which a slot's
footprint comes within a distance of another slot's.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator

import libsumo
import pytest
import sumolib

from cav_core.layout import SLOTS
from sim_bridge.config import ScenarioConfig
from sim_bridge.conflicts import polyline_distance
from sim_bridge.scenario import generate
from sim_bridge.sumo_sim import SumoSimulation

Point = tuple[float, float]
START_POS_M = 65.0
"""Lane position both vehicles of a drive start from (35 m before the stop line), the second one
shifted by the offset: room for offsets and for SUMO's insertion checks."""


def warn_simulation(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SumoSimulation]:
    """An empty road with the default scenario's junction and SUMO options, except that colliding
    vehicles stay on the road (``collision.action warn``), so the footprint check sees them
    overlap too. A copy of the scenario folder: the cached one is never edited. For a fixture to
    ``yield from``; closes the simulation at the end."""
    empty = generate(ScenarioConfig(density_veh_h_lane=0.0, initial_vehicles_per_lane=0))
    folder = tmp_path_factory.mktemp("warn") / "scenario"
    shutil.copytree(empty.folder, folder)
    cfg = ET.parse(folder / empty.sumocfg.name)
    (action,) = cfg.getroot().iter("collision.action")
    assert action.get("value") == "remove"
    action.set("value", "warn")
    cfg.write(folder / empty.sumocfg.name)
    copy = dataclasses.replace(
        empty,
        folder=folder,
        sumocfg=folder / empty.sumocfg.name,
        net=folder / empty.net.name,
        routes=folder / empty.routes.name,
        vtypes=folder / empty.vtypes.name,
    )
    simulation = SumoSimulation(copy, follower_min_gap_m=5.0, leader_lookahead_m=50.0)
    simulation.start(seed=0)
    try:
        yield simulation
    finally:
        simulation.close()


def footprint(x: float, y: float, angle_deg: float, length: float, width: float) -> list[Point]:
    """A vehicle's rectangle from SUMO's front-bumper position and heading (0 = north,
    clockwise), as a closed ring."""
    a = math.radians(angle_deg)
    hx, hy = math.sin(a), math.cos(a)  # heading
    nx, ny = hy, -hx  # to the right
    rx, ry = x - length * hx, y - length * hy
    w = width / 2
    ring = [
        (x + w * nx, y + w * ny),
        (x - w * nx, y - w * ny),
        (rx - w * nx, ry - w * ny),
        (rx + w * nx, ry + w * ny),
    ]
    return [*ring, ring[0]]


def _inside(p: Point, ring: list[Point]) -> bool:
    sides = [
        (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
        for a, b in itertools.pairwise(ring)
    ]
    return all(s >= 0 for s in sides) or all(s <= 0 for s in sides)


def clearance(ring_a: list[Point], ring_b: list[Point]) -> float:
    """Distance between two convex footprints, ``0`` if they touch or overlap."""
    if any(_inside(p, ring_b) for p in ring_a) or any(_inside(p, ring_a) for p in ring_b):
        return 0.0
    return polyline_distance(ring_a, ring_b)


_trial = 0
OnStep = Callable[[dict[int, str], float], None]
"""Called on every step both vehicles are on the road: ``{slot: vehicle id}`` and their
footprint clearance."""


def drive_pair(
    sim: SumoSimulation,
    a: int,
    b: int,
    offset_m: float,
    speed_mps: float = 10.0,
    width_m: float | None = None,
    on_step: OnStep | None = None,
) -> tuple[float, list[str]]:
    """Drive one vehicle of slot ``a`` and one of slot ``b`` through the junction at a constant
    speed with every SUMO check off, ``b`` starting ``offset_m`` further along its incoming lane;
    return their smallest footprint clearance and the collisions SUMO reported."""
    global _trial
    _trial += 1
    ids = {}
    for slot, pos in ((a, START_POS_M), (b, START_POS_M + offset_m)):
        s = SLOTS[slot]
        ids[slot] = f"pair{_trial}_{slot}"
        sim.add_vehicle(ids[slot], (s.in_edge, s.out_edge), s.lane_index, pos, speed_mps)
    sim.step()
    for vid in ids.values():
        assert vid in sim.raw, f"{vid} was not inserted"
        sim.hold_speed(vid, speed_mps)
        if width_m is not None:
            libsumo.vehicle.setWidth(vid, width_m)
    vehicle = libsumo.vehicle
    shape = {
        vid: (vehicle.getLength(vid), vehicle.getWidth(vid)) for vid in ids.values()
    }
    clear_at = 10.4 + 5.0 + 0.5  # the junction's edge, plus a vehicle length, plus 0.5 m
    smallest, collisions = math.inf, []
    for _ in range(200):
        collisions += [f"{c.collider}/{c.victim}/{c.kind}" for c in sim.step()]
        alive = [vid for vid in ids.values() if vid in sim.raw]
        if len(alive) == 2:
            rings = []
            for v in alive:
                x, y = vehicle.getPosition(v)
                rings.append(footprint(x, y, vehicle.getAngle(v), *shape[v]))
            gap = clearance(*rings)
            smallest = min(smallest, gap)
            if on_step is not None:
                on_step(ids, gap)
        done = all(
            max(abs(c) for c in vehicle.getPosition(v)) > clear_at
            and not vehicle.getRoadID(v).endswith("_in")
            for v in alive
        )
        if done:
            break
    else:
        raise AssertionError(f"slots {a} and {b} did not clear the junction")
    for vid in ids.values():
        if vid in sim.raw:
            sim.remove(vid)
    return smallest, collisions


class RoutePath:
    """A slot's route (incoming lane, internal lanes, exit lane) read with ``sumolib``, in the
    slot's arc coordinate ``u`` (0 at the stop line, SUMO's lane lengths), placing points as
    SUMO does (a lane position scaled onto the lane's shape)."""

    def __init__(self, net: sumolib.net.Net, slot: int) -> None:
        s = SLOTS[slot]
        lane = net.getEdge(s.in_edge).getLane(s.lane_index)
        lanes = [lane]
        (conn,) = [c for c in lane.getOutgoing() if c.getTo().getID() == s.out_edge]
        via = conn.getViaLaneID()
        while via:
            lanes.append(net.getLane(via))
            (conn,) = lanes[-1].getOutgoing()
            via = conn.getViaLaneID()
        lanes.append(conn.getToLane())
        self.lanes = [(lane.getShape(), lane.getLength()) for lane in lanes]
        self.start_m = -lanes[0].getLength()

    def point(self, u: float) -> Point:
        """The centre-line point at ``u`` (on the last lane past its end: its end)."""
        offset = self.start_m
        for shape, length in self.lanes:
            if u <= offset + length:
                scale = sumolib.geomhelper.polyLength(shape) / length
                x, y = sumolib.geomhelper.positionAtShapeOffset(shape, (u - offset) * scale)[:2]
                return x, y
            offset += length
        x, y = self.lanes[-1][0][-1][:2]
        return x, y

    def footprint(self, u: float, length: float, width: float) -> list[Point]:
        """SUMO's footprint of a vehicle whose front is at ``u``: heading from its back point
        (``u - length``) to its front, as SUMO's angle (:func:`footprint`)."""
        (fx, fy), (bx, by) = self.point(u), self.point(u - length)
        return footprint(fx, fy, math.degrees(math.atan2(fx - bx, fy - by)), length, width)


def _box(ring: list[Point]) -> tuple[float, float, float, float]:
    xs, ys = [p[0] for p in ring], [p[1] for p in ring]
    return min(xs), min(ys), max(xs), max(ys)


def brute_force_fronts(
    mine: RoutePath,
    theirs: RoutePath,
    fronts_mine: list[float],
    fronts_theirs: list[float],
    length: float,
    width: float,
    within_m: float,
) -> list[float]:
    """Those of ``fronts_mine`` at which ``mine``'s footprint comes within ``within_m`` of
    ``theirs``'s at one of ``fronts_theirs`` (bounding boxes further apart are skipped)."""
    others = [theirs.footprint(u, length, width) for u in fronts_theirs]
    boxes = [_box(ring) for ring in others]
    close = []
    for u in fronts_mine:
        ring = mine.footprint(u, length, width)
        x0, y0, x1, y1 = _box(ring)
        if any(
            max(0.0, b[0] - x1, x0 - b[2]) ** 2 + max(0.0, b[1] - y1, y0 - b[3]) ** 2
            < within_m**2
            and clearance(ring, other) < within_m
            for other, b in zip(others, boxes, strict=True)
        ):
            close.append(u)
    return close
