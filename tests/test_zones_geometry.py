"""Conflict zones and junction speed limits (:mod:`sim_bridge.conflicts`), checked against SUMO.

- Pure: every conflicting ordered pair has a zone both ways, inside the extended path; the
  others have none; perpendicular throughs share only a few metres; the module docstring's table
  is the computed one; the zones hold, with at most a few centimetres to spare at each end, the
  front positions at which footprints come within the margin, found by plain sampling between
  the module's samples on the network as ``sumolib`` reads it; a declared conflict whose
  footprints never come close keeps the centre-line zone; a lane whose length disagrees with its
  shape is refused; speed limits.
- libsumo: two vehicles of every conflicting pair are driven through the junction together at a
  constant speed (speed mode 0, collisions only warned) at every relative start of a sweep; each
  step both vehicles' arc coordinates are read from SUMO, and whenever their footprints touch or
  come within 5 cm, both must be in their zones of the pair (the zone guarantee). The sweep must
  make every pair touch, and the zones must not be longer than the stretch where the footprints
  actually came within the clearance margin by more than the sweep's resolution and the zones'
  sampling allowance.

Arc coordinate from SUMO: the vehicle's lane and its position on it, plus the lengths of the
route's lanes before it, minus the incoming lane's length (exactly the definition: ``u`` = 0 at
the start of the first internal lane, lane positions in SUMO's lane lengths). SUMO's odometer
plus the departure position gives the same value; the test checks that too.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Iterator
from pathlib import Path
from xml.etree import ElementTree as ET

import libsumo
import pytest
import sumolib

import sim_bridge.conflicts as conflicts_module
from cav_core.layout import SLOTS
from sim_bridge.config import JUNCTION_TYPES, ScenarioConfig
from sim_bridge.conflicts import (
    CLEARANCE_MARGIN_M,
    SWEEP_STEP_M,
    ZONE_STEP_M,
    JunctionConflicts,
    junction_geometry,
    junction_speed_limits,
)
from sim_bridge.scenario import ScenarioFiles, generate
from sim_bridge.sumo_sim import SumoSimulation
from tests.zone_helpers import (
    START_POS_M,
    RoutePath,
    brute_force_fronts,
    drive_pair,
    warn_simulation,
)

TOUCH_M = 0.05
"""Footprint clearance under which the zone guarantee must hold."""
OFFSETS_M = [float(d) for d in range(-20, 21)]
"""Relative starts swept, 1 m apart."""
SLACK_M = 1.25
"""How much longer than the close stretch the SUMO sweep measured a zone may be, at each end (see
:func:`test_zones_are_sound_and_tight_when_driven_together`). Measured, worst end per pair type
(``i``'s movement / ``j``'s): through/through 1.0 m, through/left 1.0 m, left/through 1.05 m,
left/left 1.15 m (the centre-line zones before footprints: up to 2.1 m with a through, 3.3 m
for adjacent left turns). Most of it is the sweep's resolution, 1 m."""
BRUTE_SLACK_M = 0.3
"""How much longer than the brute-force close stretch a zone may be, at each end (see
:func:`test_zones_hold_the_close_fronts_of_a_brute_force_search_tightly`; measured: 0.125 to
0.175 m where a through is involved, up to 0.275 m for adjacent left turns, which cross at a
shallow angle)."""
WITH_FOE_MATRIX = [t for t in JUNCTION_TYPES if t != "overpass"]


@pytest.fixture(scope="module")
def files() -> ScenarioFiles:
    return generate(ScenarioConfig())


@pytest.fixture(scope="module")
def geometry(files: ScenarioFiles) -> JunctionConflicts:
    return junction_geometry(files.net)


def ordered_conflicts(geometry: JunctionConflicts) -> list[tuple[int, int]]:
    return [(i, j) for i in range(8) for j in sorted(geometry.conflicts[i])]


# ------------------------------------------------------------------------------ pure
@pytest.mark.parametrize("junction_type", WITH_FOE_MATRIX)
def test_every_conflict_has_a_zone_both_ways_and_nothing_else_has(junction_type: str) -> None:
    g = junction_geometry(generate(ScenarioConfig(junction_type=junction_type)).net)
    length = g.vehicle_length_m
    assert length == 5.0
    assert len(g.zones) == 8 and all(len(row) == 8 for row in g.zones)
    for i in range(8):
        assert g.approach_length_m[i] == 100.0
        assert 10.0 < g.internal_length_m[i] < 25.0
        for j in range(8):
            zone = g.zones[i][j]
            if j not in g.conflicts[i]:
                assert zone is None, (i, j)
                continue
            assert SLOTS[i].arm != SLOTS[j].arm
            assert zone is not None and g.zones[j][i] is not None, (i, j)
            start, end = zone
            assert -2 * length <= start < end <= g.internal_length_m[i] + 2 * length, (i, j)
            assert zone != (0.0, g.internal_length_m[i]), (i, j)  # measured, not the fallback
        assert g.hold_point_m(i) <= 0.0
    assert not g.centreline_zone_pairs


def test_zones_are_where_the_paths_meet(geometry: JunctionConflicts) -> None:
    """Perpendicular throughs share 2.4 m of path each: the crossing point, half a width and the
    margin either side (the front comes within the margin of the crossing lane's swept band, or
    the rear has not yet left it), and the sampling allowance: on straight stretches the drift of
    half of each of the two sample steps, and a step each side (less up to a step each side:
    where the samples fall). The conflicting pairs' zones are all short, and the table is
    symmetric under a half turn (slot ``s`` and slot ``s + 4``)."""
    allowance = ZONE_STEP_M / 2 + SWEEP_STEP_M / 2 + ZONE_STEP_M
    half = geometry.vehicle_width_m / 2 + CLEARANCE_MARGIN_M + allowance
    for i, j in ordered_conflicts(geometry):
        start, end = geometry.zones[i][j]  # type: ignore[misc]
        if SLOTS[i].movement == SLOTS[j].movement == "through":
            # Each end's first counting sample lies up to a step inside the exact bound.
            assert 2 * half - 2 * ZONE_STEP_M <= end - start <= 2 * half + 1e-9, (i, j)
        assert end - start < 6.0, (i, j)
        assert start >= 0.0 and end <= geometry.internal_length_m[i], (i, j)
        turned = geometry.zones[(i + 4) % 8][(j + 4) % 8]
        assert turned == pytest.approx((start, end), abs=0.01), (i, j)
    # The southbound through crosses the westbound one 5.6 m into the junction, the eastbound
    # one 15.2 m in.
    assert sum(geometry.zones[0][6]) / 2 == pytest.approx(5.6, abs=0.03)  # type: ignore[arg-type]
    assert sum(geometry.zones[0][2]) / 2 == pytest.approx(15.2, abs=0.03)  # type: ignore[arg-type]
    assert [geometry.hold_point_m(s) for s in range(8)] == [0.0] * 8


def _docstring_table() -> dict[tuple[int, int], tuple[float, float]]:
    doc = conflicts_module.__doc__ or ""
    rows = re.findall(r"^(\d)\s{2,}(\S.*\S)\s*$", doc, flags=re.MULTILINE)
    table = {}
    for slot, cells in rows:
        for j, start, end in re.findall(r"(\d): (-?[\d.]+)\.\.(-?[\d.]+)", cells):
            table[(int(slot), int(j))] = (float(start), float(end))
    return table


def test_module_docstring_table_is_the_computed_one(geometry: JunctionConflicts) -> None:
    """The docstring shows the default scenario's zones rounded outwards to 0.1 m."""
    computed = {
        (i, j): (math.floor(z[0] * 10 + 1e-9) / 10, math.ceil(z[1] * 10 - 1e-9) / 10)
        for i, j in ordered_conflicts(geometry)
        if (z := geometry.zones[i][j]) is not None
    }
    assert _docstring_table() == computed


def _fronts(lo: float, hi: float, step: float) -> list[float]:
    """The module's sample grid of fronts from ``lo`` to ``hi`` (``hi`` included)."""
    n = int((hi - lo) / step + 1e-9)
    return [*(lo + k * step for k in range(n + 1)), hi]


def test_zones_hold_the_close_fronts_of_a_brute_force_search_tightly(
    files: ScenarioFiles, geometry: JunctionConflicts
) -> None:
    """Independently of the module's geometry code: the network read with ``sumolib``, SUMO's
    footprints (:meth:`RoutePath.footprint`), and fronts half way between the module's samples
    (the worst case for its sampling), every 5 cm for ``i`` and every 10 cm for ``j`` over both
    extended paths. Every front at which ``i``'s footprint comes within the margin of one of
    ``j``'s is in the zone (``start <= u <= end + L``), and the zone exceeds those fronts by at
    most :data:`BRUTE_SLACK_M` at each end. Slots 0 to 3 only: the half-turn symmetry
    (:func:`test_zones_are_where_the_paths_meet`) gives the others. Fronts well inside the zone
    are skipped (they are in it anyway; the search is slow in the crossing)."""
    net = sumolib.net.readNet(str(files.net), withInternal=True)
    paths = [RoutePath(net, s) for s in range(8)]
    length, width = geometry.vehicle_length_m, geometry.vehicle_width_m

    def between(slot: int, step: float) -> list[float]:
        grid = _fronts(-2 * length, geometry.internal_length_m[slot] + 2 * length, step)
        return [(a + b) / 2 for a, b in itertools.pairwise(grid)]

    excess = {}
    for i, j in ordered_conflicts(geometry):
        if i >= 4:
            continue
        start, end = geometry.zones[i][j]  # type: ignore[misc]
        skip = (start + 2 * BRUTE_SLACK_M, end + length - 2 * BRUTE_SLACK_M)
        mine = [u for u in between(i, ZONE_STEP_M) if not skip[0] < u < skip[1]]
        close = brute_force_fronts(
            paths[i], paths[j], mine, between(j, SWEEP_STEP_M), length, width, CLEARANCE_MARGIN_M
        )
        assert close, (i, j)
        excess[(i, j)] = (round(min(close) - start, 3), round(end + length - max(close), 3))
    assert all(0.0 <= e <= BRUTE_SLACK_M for ends in excess.values() for e in ends), excess


def test_a_declared_conflict_whose_footprints_never_come_close_keeps_the_centreline_zone(
    files: ScenarioFiles, geometry: JunctionConflicts, tmp_path: Path
) -> None:
    """Slots 0 (n through) and 7 (e left) are compatible (their footprints keep more than the
    margin apart, :mod:`tests.test_conflicts`); marked foes in the foe matrix, they conflict,
    their footprint search finds nothing, and both get the centre-line fallback, the hull of
    where their centre lines come within the capsule distance, or, as here (their centre lines
    keep farther apart too), the whole junction; the other zones do not change."""
    assert 7 not in geometry.conflicts[0]
    tree = ET.parse(files.net)
    (junction,) = [j for j in tree.getroot().iter("junction") if j.get("id") == "C"]
    requests = {int(r.get("index", "")): r for r in junction.iter("request")}
    n_links = len(requests)
    links = (geometry.movements[0].link_index, geometry.movements[7].link_index)
    for a, b in (links, links[::-1]):
        foes = list(requests[a].get("foes", ""))
        foes[n_links - 1 - b] = "1"
        requests[a].set("foes", "".join(foes))
    marked = tmp_path / "marked.net.xml"
    tree.write(marked)
    g = junction_geometry(marked)
    assert 7 in g.conflicts[0] and 0 in g.conflicts[7]
    assert g.centreline_zone_pairs == {(0, 7), (7, 0)}
    assert g.zones[0][7] == (0.0, g.internal_length_m[0])
    assert g.zones[7][0] == (0.0, g.internal_length_m[7])
    for i, j in ordered_conflicts(geometry):
        assert g.zones[i][j] == geometry.zones[i][j], (i, j)


def test_a_lane_whose_length_disagrees_with_its_shape_is_refused(
    files: ScenarioFiles, tmp_path: Path
) -> None:
    text = files.net.read_text()
    lane = '<lane id=":C_1_0" index="0" speed="9.26" length="19.35"'
    assert lane in text
    bad = tmp_path / "bad.net.xml"
    bad.write_text(text.replace(lane, lane.replace("19.35", "19.37")))
    with pytest.raises(ValueError, match=r"lane ':C_1_0' has length 19\.37 m"):
        junction_geometry(bad)
    ok = tmp_path / "ok.net.xml"
    ok.write_text(text.replace(lane, lane.replace("19.35", "19.355")))
    assert junction_geometry(ok).internal_length_m[1] == 19.355


def _speed_limits_from_sumolib(net_path: Path) -> tuple[float, ...]:
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    limits = []
    for slot in SLOTS:
        lane = net.getEdge(slot.in_edge).getLane(slot.lane_index)
        (conn,) = [c for c in lane.getOutgoing() if c.getTo().getID() == slot.out_edge]
        speeds = []
        via = conn.getViaLaneID()
        while via:
            internal = net.getLane(via)
            speeds.append(internal.getSpeed())
            (conn,) = internal.getOutgoing()
            via = conn.getViaLaneID()
        limits.append(min(speeds))
    return tuple(limits)


def test_speed_limits_on_the_default_scenario_and_the_overpass(files: ScenarioFiles) -> None:
    limits = junction_speed_limits(files.net)
    assert limits == (15.0, 9.26) * 4
    assert limits == _speed_limits_from_sumolib(files.net)
    assert junction_speed_limits(str(files.net)) is limits  # cached
    overpass = generate(ScenarioConfig(junction_type="overpass")).net
    with pytest.raises(ValueError, match="no foe matrix"):
        junction_geometry(overpass)
    limits = junction_speed_limits(overpass)
    assert limits == _speed_limits_from_sumolib(overpass)
    assert all(limits[s.index] == 15.0 for s in SLOTS if s.movement == "through")
    assert all(8.0 < limits[s.index] < 15.0 for s in SLOTS if s.movement == "left")


# ------------------------------------------------------------------------------ libsumo
@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SumoSimulation]:
    """The empty default junction, collisions only warned."""
    yield from warn_simulation(tmp_path_factory)


def lane_offsets(geometry: JunctionConflicts, slot: int) -> dict[str, float]:
    """``u`` of the start of every lane of the slot's route, from libsumo's lane lengths."""
    s = SLOTS[slot]
    offsets = {s.in_lane: -libsumo.lane.getLength(s.in_lane)}
    u = 0.0
    for lane in geometry.movements[slot].internal_lanes:
        offsets[lane] = u
        u += libsumo.lane.getLength(lane)
    offsets[f"{s.out_edge}_{s.lane_index}"] = u
    assert u == pytest.approx(geometry.internal_length_m[slot], abs=1e-9)
    assert offsets[s.in_lane] == -geometry.approach_length_m[slot]
    return offsets


@pytest.mark.sumo
def test_zones_are_sound_and_tight_when_driven_together(
    sim: SumoSimulation, files: ScenarioFiles, geometry: JunctionConflicts
) -> None:
    """Soundness: at every step of every drive where the footprints touch or come within
    :data:`TOUCH_M`, both vehicles are in their zones of the pair. Not vacuous: every pair
    touches at some offset. Tight: the front positions at which a zone counts a vehicle as in it
    (``start <= u <= end + L``) exceed, by at most :data:`SLACK_M` at each end, those at which
    footprints came within the clearance margin in the sweep. The excess is mostly the sweep's:
    at 10 m/s and 0.1 s steps it sees front positions 1 m apart, relative positions 1 m apart;
    the zones' own sampling allowance is at most :data:`BRUTE_SLACK_M` (the brute-force test)."""
    length = geometry.vehicle_length_m
    offsets = {s: lane_offsets(geometry, s) for s in range(8)}
    vehicle = libsumo.vehicle

    def arc(slot: int, vid: str, start_offset_m: float) -> float:
        """``u`` from the lane and lane position; checked against the odometer's."""
        u = offsets[slot][vehicle.getLaneID(vid)] + vehicle.getLanePosition(vid)
        departed = START_POS_M + start_offset_m
        odometer_u = vehicle.getDistance(vid) + departed - geometry.approach_length_m[slot]
        assert abs(u - odometer_u) < 1e-6, (slot, vid, u, odometer_u)
        return u

    def drive(a: int, b: int, offset: float) -> list[tuple[float, float, float]]:
        """``(u_a, u_b, clearance)`` at every step of one drive."""
        samples = []

        def on_step(ids: dict[int, str], gap: float) -> None:
            samples.append((arc(a, ids[a], 0.0), arc(b, ids[b], offset), gap))

        drive_pair(sim, a, b, offset, on_step=on_step)
        return samples

    violations = []
    close: dict[tuple[int, int], list[float]] = {}
    untouched = []
    for a, b in ordered_conflicts(geometry):
        if b < a:
            continue
        za, zb = geometry.zones[a][b], geometry.zones[b][a]
        assert za is not None and zb is not None
        touched = False
        for offset in OFFSETS_M:
            for ua, ub, gap in drive(a, b, offset):
                if gap < CLEARANCE_MARGIN_M:
                    close.setdefault((a, b), []).append(ua)
                    close.setdefault((b, a), []).append(ub)
                if gap >= TOUCH_M:
                    continue
                touched = touched or gap == 0.0
                in_a = za[0] <= ua and ua - length <= za[1]
                in_b = zb[0] <= ub and ub - length <= zb[1]
                if not (in_a and in_b):
                    violations.append((a, b, offset, round(ua, 2), round(ub, 2), gap))
        if not touched:
            untouched.append((a, b))
    assert not violations, violations
    assert not untouched, untouched
    too_long = {}
    worst: dict[str, float] = {}  # per pair type, i's movement / j's
    for (i, j), fronts in close.items():
        start, end = geometry.zones[i][j]  # type: ignore[misc]
        early, late = min(fronts) - start, end + length - max(fronts)
        kind = f"{SLOTS[i].movement}/{SLOTS[j].movement}"
        worst[kind] = round(max(worst.get(kind, 0.0), early, late), 2)
        if not (0.0 <= early <= SLACK_M and 0.0 <= late <= SLACK_M):
            too_long[(i, j)] = (round(early, 2), round(late, 2))
    assert set(close) == set(ordered_conflicts(geometry))
    assert not too_long, (too_long, worst)
