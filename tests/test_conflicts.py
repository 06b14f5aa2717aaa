"""The shield's geometric conflict table (:mod:`sim_bridge.conflicts`), checked against SUMO.

Three independent checks that movements declared compatible never touch:

- the table read from the net file equals what ``sumolib`` and the running libsumo say (link
  indices, foes, SUMO's runtime internal-lane foes);
- statically, the centre lines of every compatible pair's internal lanes, read from libsumo, stay
  at least a vehicle width (libsumo's, of the scenario's type) plus 0.2 m apart;
- dynamically, two vehicles of every compatible pair are driven through the junction by libsumo
  at once (speed mode 0, so SUMO's right of way does not stop them), at every relative timing of
  a sweep, and their footprints, built from SUMO's positions and angles, never come within the
  margin of each other; SUMO reports no collision either. The footprint check is ours because
  SUMO's junction collision check only compares vehicles on *foe* lanes: two non-foe vehicles
  overlapping would not be reported (``MSLane::detectCollisions``). So that the sweep can fail,
  the same drive makes crossing movements collide (SUMO and the footprint check agree), and
  vehicles widened until they overlap are caught by the footprint check.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Iterator

import libsumo
import pytest
import sumolib

from cav_core.layout import SLOTS
from cav_core.shield import CONFLICTS
from sim_bridge.config import JUNCTION_TYPES, ScenarioConfig
from sim_bridge.conflicts import (
    CLEARANCE_MARGIN_M,
    junction_conflicts,
    junction_geometry,
    polyline_distance,
)
from sim_bridge.scenario import HDV_TYPE, ScenarioFiles, generate
from sim_bridge.sumo_sim import SumoSimulation
from tests.test_shield import GEOMETRIC_CONFLICTS

pytestmark = pytest.mark.sumo

Point = tuple[float, float]
CROSS_ARM_PAIRS = [
    (a, b) for a in range(8) for b in range(a + 1, 8) if SLOTS[a].arm != SLOTS[b].arm
]


@pytest.fixture(scope="module")
def files() -> ScenarioFiles:
    return generate(ScenarioConfig())


WITH_FOE_MATRIX = [t for t in JUNCTION_TYPES if t != "overpass"]
"""Junction types netconvert writes a foe matrix for (``overpass`` is SUMO's ``unregulated``)."""


@pytest.mark.parametrize("junction_type", WITH_FOE_MATRIX)
def test_table_is_symmetric_irreflexive_and_same_arm_compatible(junction_type: str) -> None:
    table = junction_conflicts(generate(ScenarioConfig(junction_type=junction_type)).net)
    assert len(table) == 8
    for a in range(8):
        assert a not in table[a]
        for b in range(8):
            assert (b in table[a]) == (a in table[b])
            if SLOTS[a].arm == SLOTS[b].arm:
                assert b not in table[a]
    # Never more permissive than SUMO's foe matrix; here the clearance check adds nothing to it.
    geometry = junction_geometry(generate(ScenarioConfig(junction_type=junction_type)).net)
    assert all(geometry.sumo_foes[a] <= table[a] for a in range(8))
    assert table == geometry.sumo_foes == GEOMETRIC_CONFLICTS


def test_default_scenario_frees_six_pairs(files: ScenarioFiles) -> None:
    table = junction_conflicts(files.net)
    freed = {(a, b) for a, b in CROSS_ARM_PAIRS if b in CONFLICTS[a] and b not in table[a]}
    assert freed == {(0, 7), (1, 2), (3, 4), (5, 6), (1, 5), (3, 7)}
    assert all(table[a] <= CONFLICTS[a] for a in range(8))
    assert junction_conflicts(files.net) is table  # cached


def test_foes_and_link_indices_read_as_sumolib_reads_them(files: ScenarioFiles) -> None:
    geometry = junction_geometry(files.net)
    net = sumolib.net.readNet(str(files.net), withInternal=True)
    node = net.getNode("C")
    links = []
    for slot in SLOTS:
        lane = net.getEdge(slot.in_edge).getLane(slot.lane_index)
        (conn,) = [c for c in lane.getOutgoing() if c.getTo().getID() == slot.out_edge]
        links.append(node.getLinkIndex(conn))
        assert conn.getViaLaneID() == geometry.movements[slot.index].internal_lanes[0]
    assert links == [m.link_index for m in geometry.movements]
    for a, b in CROSS_ARM_PAIRS:
        foe = node.areFoes(links[a], links[b]) or node.areFoes(links[b], links[a])
        assert foe == (b in geometry.sumo_foes[a]), (a, b)


def test_a_junction_without_foe_matrix_raises_clearly(tmp_path) -> None:
    if "overpass" in JUNCTION_TYPES:
        with pytest.raises(ValueError, match=r"type 'unregulated'.* no foe matrix"):
            junction_conflicts(generate(ScenarioConfig(junction_type="overpass")).net)
    net = tmp_path / "bad.net.xml"
    net.write_text('<net><junction id="C" type="unregulated" incLanes="" intLanes=""/></net>')
    with pytest.raises(ValueError, match="no foe matrix"):
        junction_conflicts(net)


# ------------------------------------------------------------------------------ libsumo
@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SumoSimulation]:
    """An empty road with the default scenario's junction and SUMO options, except that colliding
    vehicles stay on the road (``collision.action warn``), so the footprint check sees them
    overlap too. A copy of the scenario folder: the cached one is never edited."""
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


def internal_lanes_from_libsumo(slot: int) -> list[str]:
    """The internal lanes SUMO's loaded network routes slot ``slot`` through (a link's fifth
    field is the internal lane it runs through, empty on the last)."""
    s = SLOTS[slot]
    (link,) = [k for k in libsumo.lane.getLinks(s.in_lane) if k[0].startswith(s.out_edge + "_")]
    lanes = []
    while link[4]:
        lanes.append(link[4])
        (link,) = libsumo.lane.getLinks(lanes[-1])
    return lanes


def test_sumo_runtime_agrees_and_compatible_centrelines_keep_clear(
    sim: SumoSimulation, files: ScenarioFiles
) -> None:
    geometry = junction_geometry(files.net)
    assert junction_conflicts(sim.files.net) == junction_conflicts(files.net)
    width = libsumo.vehicletype.getWidth(HDV_TYPE)
    assert width == geometry.vehicle_width_m == 1.8
    lanes = {s: internal_lanes_from_libsumo(s) for s in range(8)}
    for s in range(8):
        assert tuple(lanes[s]) == geometry.movements[s].internal_lanes
    shapes = {
        s: [p for lane in lanes[s] for p in libsumo.lane.getShape(lane)] for s in range(8)
    }
    table = junction_conflicts(files.net)
    for a, b in CROSS_ARM_PAIRS:
        runtime_foes = {f for lane in lanes[a] for f in libsumo.lane.getInternalFoes(lane)}
        assert bool(runtime_foes & set(lanes[b])) == (b in table[a]), (a, b)
        if b not in table[a]:
            distance = polyline_distance(shapes[a], shapes[b])
            assert distance >= width + 0.2, (a, b, distance)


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


def drive_pair(
    sim: SumoSimulation, a: int, b: int, offset_m: float, speed_mps: float = 10.0,
    width_m: float | None = None,
) -> tuple[float, list[str]]:
    """Drive one vehicle of slot ``a`` and one of slot ``b`` through the junction at a constant
    speed with every SUMO check off, ``b`` starting ``offset_m`` further along its incoming lane;
    return their smallest footprint clearance and the collisions SUMO reported."""
    global _trial
    _trial += 1
    start_m = 65.0  # 35 m before the stop line: room for offsets and for SUMO's insertion checks
    ids = {}
    for slot, pos in ((a, start_m), (b, start_m + offset_m)):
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
            rings = [footprint(*vehicle.getPosition(v), vehicle.getAngle(v), *shape[v])
                     for v in alive]
            smallest = min(smallest, clearance(*rings))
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


OFFSETS_M = [float(d) for d in range(-20, 21)]
"""Relative starts swept: 1 m apart, covering every way two paths of ~20 m can overlap in time."""


def test_compatible_pairs_never_touch_when_driven_together(
    sim: SumoSimulation, files: ScenarioFiles
) -> None:
    table = junction_conflicts(files.net)
    compatible = [(a, b) for a, b in CROSS_ARM_PAIRS if b not in table[a]]
    assert len(compatible) == 8
    worst = {}
    for a, b in compatible:
        results = [drive_pair(sim, a, b, offset) for offset in OFFSETS_M]
        assert all(not collisions for _, collisions in results), (a, b)
        worst[(a, b)] = min(gap for gap, _ in results)
    assert all(gap >= CLEARANCE_MARGIN_M for gap in worst.values()), worst


def test_crossing_pairs_do_collide_when_driven_together(
    sim: SumoSimulation, files: ScenarioFiles
) -> None:
    """The same drive is able to fail: perpendicular throughs timed to meet collide (the
    southbound one is 15.2 m from the crossing point when entering, the eastbound 5.6 m), and so
    does every pair the table calls conflicting, at some timing; SUMO and the footprint check
    agree on each collision."""
    gap, collisions = drive_pair(sim, 0, 2, -9.6)
    assert gap == 0.0 and collisions and all(c.endswith("/junction") for c in collisions)
    table = junction_conflicts(files.net)
    for a, b in CROSS_ARM_PAIRS:
        if b not in table[a]:
            continue
        for offset in sorted(OFFSETS_M, key=abs):
            gap, collisions = drive_pair(sim, a, b, offset)
            assert (gap == 0.0) == bool(collisions), (a, b, offset, gap, collisions)
            if collisions:
                break
        else:
            raise AssertionError(f"conflicting slots {a} and {b} never met")


def test_footprint_check_catches_what_sumo_does_not(sim: SumoSimulation) -> None:
    """Vehicles 4 m wide on lanes 3.2 m apart overlap: the footprint check sees it (SUMO's
    junction collision check does not compare non-foe lanes, so the test relies on ours)."""
    gap, _ = drive_pair(sim, 0, 7, 0.0, width_m=4.0)
    assert gap == 0.0
