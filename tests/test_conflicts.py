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
from tests.zone_helpers import drive_pair, warn_simulation

pytestmark = pytest.mark.sumo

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
    """The empty default junction, collisions only warned (:func:`warn_simulation`)."""
    yield from warn_simulation(tmp_path_factory)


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
