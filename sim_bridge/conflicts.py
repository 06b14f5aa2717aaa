"""Which slot movements conflict inside junction ``C``, read from the generated SUMO network.

Why: the shield (:mod:`cav_core.shield`) grants the junction only to slot vehicles whose movements
do not conflict. Its built-in table (:data:`cav_core.shield.CONFLICTS`) is conservative: every
pair of movements from different arms conflicts except opposite throughs, which caps the
junction's capacity. The network netconvert generated knows better: it holds SUMO's own foe matrix
(which links cross or merge) and the exact centre lines of the lanes through the junction. This
module reads both, with ``xml.etree`` only (no SUMO process), and builds the table the shield is
given.

How, for every slot (:data:`cav_core.layout.SLOTS`):

- its connection is the one from lane ``lane_index`` of ``in_edge`` to ``out_edge``; its *link
  index* at the junction counts the connections in the junction's ``incLanes`` order, each lane's
  connections in file order (as ``sumolib.net.node.Node.getLinkIndex``; checked against the
  junction's ``intLanes``). The connection's ``linkIndex`` attribute is not used: it exists on
  traffic-light-controlled connections only and is the index of the signal, which need not be the
  junction's link index;
- its internal lanes are the chain of ``:C_*`` lanes the connection runs through: its ``via``
  lane, then the ``via`` of the connection leaving that lane, and so on (a left turn that waits
  inside the junction for oncoming traffic has two, split at an internal junction);
- its *path* is the centre line a vehicle's front follows while any part of the vehicle is in the
  junction: the last vehicle length of the incoming lane, the internal lanes, the first vehicle
  length of the exit lane;
- SUMO's foe matrix: ``<request index="k" foes="...">`` of ``<junction id="C">``; the string is
  written with link 0 last, so link ``j`` is character ``-1 - j`` (as
  ``sumolib.net.node.Node.areFoes`` reads it). Foes are links whose paths cross or merge,
  regardless of who has the right of way (that is ``response``), which is what the shield needs.

Footprints: a vehicle is a ``width`` x ``length`` rectangle whose front and rear centres lie on its
path (SUMO's bounding box). On a curve the rectangle's long side cuts inside the arc by at most the
path's *bulge*, the largest distance of the path from the chord between any two of its points a
vehicle length apart (``L^2 / 8R`` on a smooth arc of radius ``R``; SUMO's vehicles follow the
lane polylines, whose kinks make it 0.61 m for this junction's left turns; 0 for throughs). So two
vehicles on paths ``a`` and ``b`` can never touch if the paths stay
``width + bulge_a + bulge_b`` apart; the table asks for ``margin`` (0.2 m) more than that.

Two movements of different arms **conflict** if SUMO calls them foes (either direction) **or** their
paths come closer than that required distance anywhere: the union is deliberate, a pair that
SUMO's right-of-way model lets pass each other but whose vehicles could scrape is treated as
conflicting, so the table is never less safe than either source. (It matters beyond right of way:
SUMO's junction collision check only compares vehicles on foe lanes, so a scrape between non-foes
would not even be reported.) Movements of the same arm never conflict: they use separate lanes
that each feed their own exit lane and the vehicles never change lane; if their paths come too
close, the layout's assumption is broken and parsing raises ``ValueError``.

The table is only as good as the network's junction logic: junction types that carry a foe matrix
(``priority``, ``right_before_left``, ``allway_stop``, ``traffic_light``) work; a junction without
``request`` elements (``unregulated``, or a network built without internal lanes) raises
``ValueError``. Parses are cached per resolved path and parameters: generated scenario folders are
named by their content's digest, so the network at a path does not change.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

from cav_core.layout import SLOTS

JUNCTION_ID = "C"
DEFAULT_VEHICLE_WIDTH_M = 1.8
"""SUMO's default width of the ``passenger`` class; the scenario's vTypes set no width."""
DEFAULT_VEHICLE_LENGTH_M = 5.0
"""The scenario's default vehicle length (:attr:`ScenarioConfig.vehicle_length_m`)."""
CLEARANCE_MARGIN_M = 0.2
"""Clearance two compatible vehicles keep beyond touching."""
_BULGE_STEP_M = 0.1
"""Spacing of the front positions at which a path's bulge is evaluated."""

Point = tuple[float, float]


@dataclasses.dataclass(frozen=True)
class Movement:
    """One slot's way through the junction."""

    slot: int
    link_index: int
    """Index of the slot's connection in the junction's foe matrix."""
    internal_lanes: tuple[str, ...]
    """The ``:C_*`` lanes it drives through, in order."""
    internal_centreline: tuple[Point, ...]
    """The internal lanes' shapes joined."""
    path: tuple[Point, ...]
    """Centre line the front follows while the vehicle is in the junction: the internal lanes
    with a vehicle length of the incoming lane before and of the exit lane after."""
    bulge_m: float
    """Largest distance of :attr:`path` from the chord between two of its points a vehicle
    length apart: how far a vehicle's side can cut inside a curve."""


@dataclasses.dataclass(frozen=True)
class JunctionConflicts:
    """Everything :func:`junction_geometry` read and derived; lists are indexed by slot."""

    junction_type: str
    movements: tuple[Movement, ...]
    sumo_foes: tuple[frozenset[int], ...]
    """Slots whose links SUMO's foe matrix marks as foes (made symmetric)."""
    min_distance_m: tuple[tuple[float, ...], ...]
    """``min_distance_m[i][j]``: closest approach of the two paths (``0`` on the diagonal)."""
    vehicle_width_m: float
    margin_m: float
    conflicts: tuple[frozenset[int], ...]
    """``conflicts[i]``: slots conflicting with slot ``i`` (SUMO foes, or too close)."""

    def required_distance_m(self, a: int, b: int) -> float:
        """How far apart the paths of slots ``a`` and ``b`` must stay to be compatible."""
        bulges = self.movements[a].bulge_m + self.movements[b].bulge_m
        return self.vehicle_width_m + bulges + self.margin_m

    def too_close(self, a: int, b: int) -> bool:
        """Whether vehicles of the two slots could come within the margin of touching."""
        return self.min_distance_m[a][b] < self.required_distance_m(a, b)


# ------------------------------------------------------------------------------ geometry
def _point_segment_distance(p: Point, a: Point, b: Point) -> float:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0.0 else ((p[0] - ax) * dx + (p[1] - ay) * dy) / length2
    t = min(1.0, max(0.0, t))
    return math.hypot(p[0] - ax - t * dx, p[1] - ay - t * dy)


def _cross(o: Point, a: Point, b: Point) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _segments_cross(a: Point, b: Point, c: Point, d: Point) -> bool:
    """Proper crossing of segments ab and cd (touching cases give distance 0 anyway)."""
    d1, d2 = _cross(c, d, a), _cross(c, d, b)
    d3, d4 = _cross(a, b, c), _cross(a, b, d)
    return d1 * d2 < 0 and d3 * d4 < 0


def segment_distance(a: Point, b: Point, c: Point, d: Point) -> float:
    """Minimum distance between segments ab and cd (``0`` if they cross)."""
    if _segments_cross(a, b, c, d):
        return 0.0
    return min(
        _point_segment_distance(a, c, d),
        _point_segment_distance(b, c, d),
        _point_segment_distance(c, a, b),
        _point_segment_distance(d, a, b),
    )


def polyline_distance(p: Sequence[Point], q: Sequence[Point]) -> float:
    """Minimum distance between two polylines (each at least two points)."""
    return min(
        segment_distance(p[i], p[i + 1], q[k], q[k + 1])
        for i in range(len(p) - 1)
        for k in range(len(q) - 1)
    )


def _arc_lengths(points: Sequence[Point]) -> list[float]:
    out = [0.0]
    for a, b in itertools.pairwise(points):
        out.append(out[-1] + math.dist(a, b))
    return out


def _point_at(points: Sequence[Point], arcs: Sequence[float], s: float) -> Point:
    """The point at arc length ``s`` (clamped to the ends)."""
    if s <= 0.0:
        return points[0]
    for i in range(1, len(points)):
        if s <= arcs[i]:
            seg = arcs[i] - arcs[i - 1]
            t = 0.0 if seg == 0.0 else (s - arcs[i - 1]) / seg
            (ax, ay), (bx, by) = points[i - 1], points[i]
            return ax + t * (bx - ax), ay + t * (by - ay)
    return points[-1]


def _head(points: Sequence[Point], length: float) -> list[Point]:
    """The first ``length`` metres of a polyline."""
    arcs = _arc_lengths(points)
    inner = [p for p, s in zip(points, arcs, strict=True) if 0.0 < s < length]
    return [points[0], *inner, _point_at(points, arcs, length)]


def _tail(points: Sequence[Point], length: float) -> list[Point]:
    """The last ``length`` metres of a polyline."""
    return list(reversed(_head(list(reversed(points)), length)))


def _join(*parts: Sequence[Point]) -> list[Point]:
    out: list[Point] = []
    for part in parts:
        for p in part:
            if not out or math.dist(out[-1], p) > 1e-9:
                out.append(p)
    return out


def path_bulge(points: Sequence[Point], length: float) -> float:
    """Largest distance of the polyline from the chord between two of its points ``length``
    apart (along it): how far inside a curve a rectangle with front and rear on it reaches."""
    arcs = _arc_lengths(points)
    worst = 0.0
    k = 0
    while (front := length + k * _BULGE_STEP_M) <= arcs[-1] + 1e-9:
        rear_s = front - length
        a, b = _point_at(points, arcs, rear_s), _point_at(points, arcs, front)
        for p, s in zip(points, arcs, strict=True):
            if rear_s < s < front:
                worst = max(worst, _point_segment_distance(p, a, b))
        k += 1
    return worst


# ------------------------------------------------------------------------------ network
def _shape(text: str) -> list[Point]:
    points = []
    for pair in text.split():
        x, y = pair.split(",")[:2]
        points.append((float(x), float(y)))
    return points


def _lane_key(lane_id: str) -> tuple[str, str]:
    """``"n_in_1"`` -> ``("n_in", "1")``; ``":C_3_0"`` -> ``(":C_3", "0")``."""
    edge, _, index = lane_id.rpartition("_")
    return edge, index


def _parse(
    net_path: Path, vehicle_width_m: float, vehicle_length_m: float, margin_m: float
) -> JunctionConflicts:
    root = ET.parse(net_path).getroot()
    junction = next((j for j in root.iter("junction") if j.get("id") == JUNCTION_ID), None)
    if junction is None:
        raise ValueError(f"{net_path}: no junction {JUNCTION_ID!r}")
    junction_type = junction.get("type", "")
    requests = {int(r.get("index", "-1")): r.get("foes", "") for r in junction.iter("request")}
    if not requests:
        raise ValueError(
            f"{net_path}: junction {JUNCTION_ID!r} (type {junction_type!r}) has no foe matrix "
            "(no <request> elements), so its conflicts cannot be read from the network; "
            "cav_core.shield.CONFLICTS is the layout-only fallback"
        )
    lane_shapes = {
        lane.get("id", ""): _shape(lane.get("shape", ""))
        for edge in root.iter("edge")
        for lane in edge.iter("lane")
    }
    # Connections by (from edge, from lane), in file order.
    outgoing: dict[tuple[str, str], list[ET.Element]] = {}
    for conn in root.iter("connection"):
        outgoing.setdefault((conn.get("from", ""), conn.get("fromLane", "")), []).append(conn)

    # The junction's link indices: incLanes order, each lane's connections in file order.
    link_of: dict[tuple[str, str, str], int] = {}
    link_conn: list[ET.Element] = []
    for lane_id in junction.get("incLanes", "").split():
        for conn in outgoing.get(_lane_key(lane_id), []):
            link_of[(*_lane_key(lane_id), conn.get("to", ""))] = len(link_conn)
            link_conn.append(conn)
    n_links = len(link_conn)
    int_lanes = junction.get("intLanes", "").split()

    movements = []
    for slot in SLOTS:
        key = (slot.in_edge, str(slot.lane_index), slot.out_edge)
        if key not in link_of:
            raise ValueError(
                f"{net_path}: no connection {slot.in_lane} -> {slot.out_edge} at junction "
                f"{JUNCTION_ID!r} (slot {slot.index})"
            )
        index = link_of[key]
        chain: list[str] = []
        conn = link_conn[index]
        while conn.get("via"):
            via = conn.get("via", "")
            leaving = outgoing.get(_lane_key(via), [])
            if via in chain or via not in lane_shapes or len(leaving) != 1:
                raise ValueError(f"{net_path}: broken internal lane chain at {via!r}")
            chain.append(via)
            conn = leaving[0]
        if not chain:
            raise ValueError(
                f"{net_path}: connection {slot.in_lane} -> {slot.out_edge} has no internal lane "
                "(network built without internal links?)"
            )
        if len(int_lanes) == n_links and int_lanes[index] not in chain:
            raise ValueError(
                f"{net_path}: link {index} should run through {int_lanes[index]!r} but its "
                f"internal lanes are {chain}: the link index computation is wrong"
            )
        exit_lane = f"{conn.get('to')}_{conn.get('toLane')}"
        if conn.get("to") != slot.out_edge or exit_lane not in lane_shapes:
            raise ValueError(f"{net_path}: slot {slot.index}'s chain ends at {exit_lane!r}")
        internal = _join(*(lane_shapes[lane] for lane in chain))
        path = _join(
            _tail(lane_shapes[slot.in_lane], vehicle_length_m),
            internal,
            _head(lane_shapes[exit_lane], vehicle_length_m),
        )
        movements.append(
            Movement(
                slot=slot.index,
                link_index=index,
                internal_lanes=tuple(chain),
                internal_centreline=tuple(internal),
                path=tuple(path),
                bulge_m=path_bulge(path, vehicle_length_m),
            )
        )

    def sumo_foe(a: int, b: int) -> bool:
        foes = requests.get(a, "")
        if len(foes) != n_links:
            raise ValueError(f"{net_path}: request {a} has {len(foes)} foe bits, {n_links} links")
        return foes[n_links - 1 - b] == "1"

    n = len(SLOTS)
    foes_of: list[set[int]] = [set() for _ in range(n)]
    distances = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            mi, mj = movements[i], movements[j]
            distances[i][j] = distances[j][i] = polyline_distance(mi.path, mj.path)
            if SLOTS[i].arm != SLOTS[j].arm and (
                sumo_foe(mi.link_index, mj.link_index) or sumo_foe(mj.link_index, mi.link_index)
            ):
                foes_of[i].add(j)
                foes_of[j].add(i)
    table = JunctionConflicts(
        junction_type=junction_type,
        movements=tuple(movements),
        sumo_foes=tuple(frozenset(f) for f in foes_of),
        min_distance_m=tuple(tuple(row) for row in distances),
        vehicle_width_m=vehicle_width_m,
        margin_m=margin_m,
        conflicts=(),
    )
    conflicts = []
    for i in range(n):
        row = set(table.sumo_foes[i])
        for j in range(n):
            if j == i or not table.too_close(i, j):
                continue
            if SLOTS[j].arm == SLOTS[i].arm:
                raise ValueError(
                    f"{net_path}: slots {i} and {j} of arm {SLOTS[i].arm!r} come within "
                    f"{distances[i][j]:.2f} m: the layout's separate-lanes assumption fails"
                )
            row.add(j)
        conflicts.append(frozenset(row))
    return dataclasses.replace(table, conflicts=tuple(conflicts))


@functools.lru_cache(maxsize=32)
def _cached(
    net_path: str, vehicle_width_m: float, vehicle_length_m: float, margin_m: float
) -> JunctionConflicts:
    return _parse(Path(net_path), vehicle_width_m, vehicle_length_m, margin_m)


def junction_geometry(
    net_path: Path | str,
    vehicle_width_m: float = DEFAULT_VEHICLE_WIDTH_M,
    vehicle_length_m: float = DEFAULT_VEHICLE_LENGTH_M,
    margin_m: float = CLEARANCE_MARGIN_M,
) -> JunctionConflicts:
    """Movements, SUMO foes, path distances and conflict table of junction ``C`` of a network.

    Raises ``ValueError`` if the network lacks the junction, a slot's connection, its internal
    lanes or a foe matrix, or if two lanes of one arm come too close (see the module docstring).
    """
    if not (vehicle_width_m > 0 and vehicle_length_m > 0 and margin_m >= 0):
        raise ValueError(
            f"vehicle_width_m={vehicle_width_m}, vehicle_length_m={vehicle_length_m} and "
            f"margin_m={margin_m}: width and length must be > 0, the margin >= 0"
        )
    return _cached(
        str(Path(net_path).resolve()),
        float(vehicle_width_m),
        float(vehicle_length_m),
        float(margin_m),
    )


def junction_conflicts(
    net_path: Path | str,
    vehicle_width_m: float = DEFAULT_VEHICLE_WIDTH_M,
    vehicle_length_m: float = DEFAULT_VEHICLE_LENGTH_M,
    margin_m: float = CLEARANCE_MARGIN_M,
) -> tuple[frozenset[int], ...]:
    """``conflicts[i]``: the slots whose movements conflict with slot ``i``'s, for
    :func:`cav_core.shield.stop_line_obstacles` ``(conflicts=...)``. Symmetric, irreflexive,
    same-arm slots compatible."""
    return junction_geometry(net_path, vehicle_width_m, vehicle_length_m, margin_m).conflicts
