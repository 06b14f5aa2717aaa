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

**Arc coordinate.** Each slot measures its route in metres, ``u``: 0 at the start of its first
internal lane (the end of its incoming lane: the stop line), negative on the incoming lane,
``internal_length_m`` at the start of its exit lane. It is measured in SUMO's lane lengths, the
unit of lane positions and odometers, so the road side reads it from the simulation (lane
position plus the lengths of the route's lanes before it, minus the incoming lane's length; or
odometer plus departure position minus that length). The geometry puts ``u`` where SUMO does:
every lane of every route must have a shape as long as its ``length`` within
:data:`LENGTH_TOLERANCE_M` (SUMO's own tolerance is wider), else parsing raises ``ValueError``
naming the lane. A vehicle whose front is at ``u`` covers the centre-line *arc* ``[u - L, u]``.

**Conflict zones.** The road side (:mod:`cav_core.zones`) reserves, instead of the whole junction,
the stretch of each path where a conflicting vehicle can be met. A vehicle's *footprint* is
SUMO's rectangle (as :func:`tests.zone_helpers.footprint` builds it from SUMO's position and
angle): its front centre on the centre line at ``u``, heading along the chord from the point at
``u - L`` (SUMO's angle is the direction from the back position to the front), ``L`` long and
``width`` wide. A slot's *extended path* is ``u`` in ``[-2L, internal_length + 2L]``: every
front position at which any part of the vehicle is within a vehicle length of the junction. For
every ordered pair ``(i, j)`` with ``j`` in ``conflicts[i]``, ``F_ij`` is the set of front
positions of ``i`` on its extended path at which its footprint comes within ``margin`` of the
footprint of a vehicle of ``j`` at *any* front position on ``j``'s extended path, and
``Z_ij = (start_m, end_m) = (min F_ij, max F_ij - L)``, so that the road side's test ``u >= start
and u - L <= end`` reads ``min F_ij <= u <= max F_ij``. (If ``F_ij`` is shorter than ``L``,
``end`` is raised to ``start``: a longer zone, still sound.)

Computed on samples, made conservative: ``i``'s fronts every :data:`ZONE_STEP_M` (5 cm), ``j``'s
every :data:`SWEEP_STEP_M` (10 cm), both ends included. Each sample carries its *drift*, a bound on
how far any point of a footprint whose front lies in the sample's cell (half way to each neighbour)
is from the same point of the sample's footprint: the front's path length in the cell, plus the turn
of the heading (bounded by how much the chord can change, the integral of the front's and the rear
point's velocity difference: 0 on a straight stretch) times the farthest corner's distance from the
front centre. That is half a step on straight stretches, and up to 0.047 m (5 cm steps) and 0.095 m
(10 cm steps) on the left turns. A sample of ``i`` counts if its footprint comes within ``margin``
plus the two drifts of a sample of ``j``'s, so every front of ``F_ij`` lies in the cell of a sample
that counts; the first and last that count, widened by a step each side, bound ``F_ij``. Only
``j``'s footprints filed in the cells of a :data:`_GRID_M` grid near ``i``'s footprint's box are
compared, and ``i``'s samples are scanned inwards from each end until one counts, so the whole table
takes about half a second (cached). If ``F_ij`` reaches an end of the extended path, parsing raises
``ValueError`` (footprints beyond it could be close too); none does. A declared conflict whose
footprints never come within the margin (``F_ij`` empty: a SUMO foe with room to spare) keeps the
centre-line zone of the previous version, the hull of the points of ``i``'s centre line closer to
``j``'s than ``width + margin`` plus local bulges (or ``(0, internal_length)`` if none is), and is
listed in :attr:`JunctionConflicts.centreline_zone_pairs`; none is here. Same-arm and compatible
pairs have ``None``.

*Guarantee*: put ``i``'s front at ``u_i`` and ``j``'s at ``u_j``, both on their extended paths.
If their footprints touch, or come within ``margin``, then ``u_i`` is in ``F_ij`` and ``u_j`` in
``F_ji``: two vehicles of conflicting movements can touch only while *both* are in their zones
of the pair, ``u_i >= start_ij`` and ``u_i - L <= end_ij``, and ``u_j >= start_ji`` and ``u_j - L
<= end_ji``. Beyond the extended paths the vehicles are on their straight incoming or exit
lanes, more than a vehicle length from the junction, and no footprint at the ends of the
extended paths comes within the margin of a conflicting one (else the ``ValueError``).
(:mod:`tests.test_zones_geometry` drives every conflicting pair through SUMO at every relative
timing of a sweep and checks it, and compares the zones with a finer brute-force ``F``.)
:meth:`JunctionConflicts.hold_point_m` is where a vehicle allowed into none of its zones stops:
the stop line, or an earlier zone start.

The default scenario's zones (``vehicle_length_m`` 5, width 1.8, margin 0.2; rounded outwards to
0.1 m; ``inner``: ``internal_length_m``). All start inside the junction, so every hold point is
the stop line; perpendicular throughs share 2.4 m of path (the crossing point, half a width and
the margin either side, and the sampling allowance: 7.5 cm of drift and a step each side):

====  =========  =====  ==================================================================
slot  movement   inner  zones with ``j``: ``start..end``
====  =========  =====  ==================================================================
0     n through  20.80  2: 14.0..16.4   3: 8.8..12.6    5: 8.2..12.0    6: 4.4..6.8
1     n left     19.35  3: 3.2..8.6     4: 11.4..15.1   6: 4.3..8.0     7: 10.9..16.2
2     w through  20.80  0: 4.4..6.8     4: 14.0..16.4   5: 8.8..12.6    7: 8.2..12.0
3     w left     19.35  0: 4.3..8.0     1: 10.9..16.2   5: 3.2..8.6     6: 11.4..15.1
4     s through  20.80  1: 8.2..12.0    2: 4.4..6.8     6: 14.0..16.4   7: 8.8..12.6
5     s left     19.35  0: 11.4..15.1   2: 4.3..8.0     3: 10.9..16.2   7: 3.2..8.6
6     e through  20.80  0: 14.0..16.4   1: 8.8..12.6    3: 8.2..12.0    4: 4.4..6.8
7     e left     19.35  1: 3.2..8.6     2: 11.4..15.1   4: 4.3..8.0     5: 10.9..16.2
====  =========  =====  ==================================================================

Compared with the previous centre-line zones (capsules of width, bulges and margin), each end is
0.9 to 1.3 m closer for pairs with a through (a perpendicular crossing: 2.4 m instead of 4.2 m)
and 2.1 to 2.2 m for adjacent left turns (5.4 m instead of 9.7 m).

**Speed limits.** :func:`junction_speed_limits` gives each slot the lowest ``speed`` of the
internal lanes its connection runs through (here 15 m/s straight on, 9.26 m/s turning left). It
needs only the connections, not the foe matrix, so it works on every junction type.

The table is only as good as the network's junction logic: junction types that carry a foe matrix
(``priority``, ``right_before_left``, ``allway_stop``, ``traffic_light``) work; a junction without
``request`` elements (``unregulated``, or a network built without internal lanes) raises
``ValueError`` (:func:`junction_speed_limits` works on ``unregulated`` ones too). Parses are cached
per resolved path and parameters: generated scenario folders are named by their content's digest,
so the network at a path does not change.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import itertools
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from pathlib import Path

from cav_core.junction_map import JunctionMap, path_from_points
from cav_core.layout import SLOTS
from cav_core.zones import ZoneTable

JUNCTION_ID = "C"
DEFAULT_VEHICLE_WIDTH_M = 1.8
"""SUMO's default width of the ``passenger`` class; the scenario's vTypes set no width."""
DEFAULT_VEHICLE_LENGTH_M = 5.0
"""The scenario's default vehicle length (:attr:`ScenarioConfig.vehicle_length_m`)."""
CLEARANCE_MARGIN_M = 0.2
"""Clearance two compatible vehicles keep beyond touching."""
_BULGE_STEP_M = 0.1
"""Spacing of the front positions at which a path's bulge is evaluated."""
ZONE_STEP_M = 0.05
"""Spacing of a slot's own footprint samples when its zones are computed (and of the centre-line
fallback's samples and of the front positions at which its local bulge is evaluated)."""
LENGTH_TOLERANCE_M = 0.01
"""How far a lane's ``length`` may differ from its shape's length (the arc coordinate needs
them equal)."""
_STRAIGHT_M = 1e-6
"""A placement whose arc lies this close to its chord is straight (rounding noise)."""
_CHUNK_M = 1.0
"""Length of the stretches of centre line compared first, so that far-apart ones are skipped."""
SWEEP_STEP_M = 0.1
"""Spacing of the front positions of the conflicting movement's footprints a slot's footprints
are compared with (its own lie :data:`ZONE_STEP_M` apart)."""
_GRID_M = 2.0
"""Cell size of the grid the swept footprints are filed in by bounding box."""
_GROUP = 10
"""Consecutive swept footprints whose joint bounding box rules out far samples at once."""

Point = tuple[float, float]
Zone = tuple[float, float]
"""``(start_m, end_m)`` in a slot's arc coordinate."""
Box = tuple[float, float, float, float]
"""``(x_min, y_min, x_max, y_max)``."""
Quad = tuple[Point, Point, Point, Point]
"""A footprint rectangle's corners, in order around it."""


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
    vehicle_length_m: float
    internal_length_m: tuple[float, ...]
    """Per slot: the summed lengths of its internal lanes; its exit lane starts at this ``u``."""
    approach_length_m: tuple[float, ...]
    """Per slot: its incoming lane's length; ``u`` = lane position on that lane minus this."""
    zones: tuple[tuple[Zone | None, ...], ...]
    """``zones[i][j]``: conflict zone ``Z_ij`` in slot ``i``'s arc coordinate for every ``j`` in
    ``conflicts[i]`` (``None`` otherwise); see the module docstring for what it guarantees."""
    centreline_zone_pairs: frozenset[tuple[int, int]] = frozenset()
    """Ordered pairs ``(i, j)`` of ``conflicts`` whose footprints never come within the margin
    (F empty), so ``zones[i][j]`` is the centre-line fallback (module docstring); none here."""

    def required_distance_m(self, a: int, b: int) -> float:
        """How far apart the paths of slots ``a`` and ``b`` must stay to be compatible."""
        bulges = self.movements[a].bulge_m + self.movements[b].bulge_m
        return self.vehicle_width_m + bulges + self.margin_m

    def too_close(self, a: int, b: int) -> bool:
        """Whether vehicles of the two slots could come within the margin of touching."""
        return self.min_distance_m[a][b] < self.required_distance_m(a, b)

    def hold_point_m(self, slot: int) -> float:
        """Where a vehicle of ``slot`` that may enter none of its zones must stop (its front, in
        its arc coordinate): the stop line, or its earliest zone start if that comes before."""
        return min([0.0, *(zone[0] for zone in self.zones[slot] if zone is not None)])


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


@dataclasses.dataclass(frozen=True)
class _Lane:
    """What the network says of one lane."""

    shape: tuple[Point, ...]
    length_m: float
    """SUMO's ``length``: the lane positions (and odometers) of vehicles run from 0 to it."""
    speed_mps: float


@dataclasses.dataclass(frozen=True)
class _Route:
    """A slot's connection through the junction: its link index and the lanes it drives."""

    slot: int
    link_index: int
    in_lane: str
    internal_lanes: tuple[str, ...]
    exit_lane: str


def _load(net_path: Path) -> tuple[ET.Element, ET.Element]:
    """The network's root element and its junction :data:`JUNCTION_ID`."""
    root = ET.parse(net_path).getroot()
    junction = next((j for j in root.iter("junction") if j.get("id") == JUNCTION_ID), None)
    if junction is None:
        raise ValueError(f"{net_path}: no junction {JUNCTION_ID!r}")
    return root, junction


def _lanes(net_path: Path, root: ET.Element) -> dict[str, _Lane]:
    lanes = {}
    for edge in root.iter("edge"):
        for lane in edge.iter("lane"):
            lane_id = lane.get("id", "")
            try:
                length, speed = float(lane.get("length", "")), float(lane.get("speed", ""))
            except ValueError:
                message = f"{net_path}: lane {lane_id!r} lacks its length or speed"
                raise ValueError(message) from None
            lanes[lane_id] = _Lane(tuple(_shape(lane.get("shape", ""))), length, speed)
    return lanes


def _routes(
    net_path: Path, root: ET.Element, junction: ET.Element, lanes: dict[str, _Lane]
) -> tuple[tuple[_Route, ...], int]:
    """Every slot's link index and lanes, and the junction's number of links: the chain walk
    of the module docstring. Needs no foe matrix, so it works on every junction type (an
    ``unregulated`` one included)."""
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

    routes = []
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
            if via in chain or via not in lanes or len(leaving) != 1:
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
        if conn.get("to") != slot.out_edge or exit_lane not in lanes:
            raise ValueError(f"{net_path}: slot {slot.index}'s chain ends at {exit_lane!r}")
        if slot.in_lane not in lanes:
            raise ValueError(f"{net_path}: no lane {slot.in_lane!r}")
        routes.append(_Route(slot.index, index, slot.in_lane, tuple(chain), exit_lane))
    return tuple(routes), n_links


# ------------------------------------------------------------------------------ zones
@dataclasses.dataclass(frozen=True)
class _Line:
    """A polyline parametrised by a slot's arc coordinate: vertex ``k`` lies at ``us[k]``."""

    us: tuple[float, ...]
    points: tuple[Point, ...]

    def at(self, u: float) -> Point:
        """The point at ``u`` (clamped to the ends)."""
        k = bisect.bisect_right(self.us, u)
        if k == 0:
            return self.points[0]
        if k == len(self.us):
            return self.points[-1]
        u0, u1 = self.us[k - 1], self.us[k]
        t = (u - u0) / (u1 - u0)
        (ax, ay), (bx, by) = self.points[k - 1], self.points[k]
        return ax + t * (bx - ax), ay + t * (by - ay)

    def clip(self, u0: float, u1: float) -> _Line:
        """The stretch ``[u0, u1]`` (``u0 < u1``), still parametrised by ``u``."""
        inner = [(u, p) for u, p in zip(self.us, self.points, strict=True) if u0 < u < u1]
        return _Line(
            (u0, *(u for u, _ in inner), u1),
            (self.at(u0), *(p for _, p in inner), self.at(u1)),
        )


def _centre_line(net_path: Path, route: _Route, lanes: dict[str, _Lane]) -> _Line:
    """The slot's whole route (incoming, internal, exit lanes) in its arc coordinate.

    Each lane's vertices get ``u`` from SUMO's lane length (the odometer's unit), the shape's own
    length stretched onto it; the two must agree within :data:`LENGTH_TOLERANCE_M`, or ``u`` read
    from the simulation would not be where the geometry puts it.
    """
    us: list[float] = []
    points: list[Point] = []
    offset = -lanes[route.in_lane].length_m
    for lane_id in (route.in_lane, *route.internal_lanes, route.exit_lane):
        lane = lanes[lane_id]
        arcs = _arc_lengths(lane.shape)
        if len(lane.shape) < 2 or abs(arcs[-1] - lane.length_m) > LENGTH_TOLERANCE_M:
            raise ValueError(
                f"{net_path}: lane {lane_id!r} has length {lane.length_m} m but its shape is "
                f"{arcs[-1]:.3f} m long (more than {LENGTH_TOLERANCE_M} m apart): lane "
                "positions would not match the geometry"
            )
        scale = lane.length_m / arcs[-1]
        for arc, point in zip(arcs, lane.shape, strict=True):
            u = offset + arc * scale
            if not us or u > us[-1] + 1e-9:
                us.append(u)
                points.append(point)
        offset += lane.length_m
    return _Line(tuple(us), tuple(points))


@dataclasses.dataclass(frozen=True)
class _Chunk:
    """A stretch of a centre line, with what the coarse comparison needs."""

    u0: float
    u1: float
    points: tuple[Point, ...]
    bulge_m: float
    """Local bulge bound of the stretch widened by half a sampling step each side."""
    box: Box


class _ZoneLine:
    """For the centre-line fallback zone: one slot's centre line where zones are looked for,
    ``u`` in ``[lo, hi]`` (clipped to its route's lanes), with the bulge of every vehicle
    placement on it and its chunks."""

    def __init__(self, line: _Line, lo: float, hi: float, length: float, step: float) -> None:
        self.lo = max(lo, line.us[0])
        self.hi = min(hi, line.us[-1])
        if self.hi - self.lo < length + step:
            raise ValueError(f"a route of {self.hi - self.lo:.2f} m is shorter than a vehicle")
        self.line = line.clip(self.lo, self.hi)
        self.length = length
        self.step = step
        # Bulge of the placements whose fronts lie on the grid lo + L + k * step (and at hi).
        n_fronts = int((self.hi - self.lo - length) / step) + 1
        fronts = [self.lo + length + k * step for k in range(n_fronts)]
        if fronts[-1] < self.hi:
            fronts.append(self.hi)
        self.fronts = fronts
        self.placement_bulge = [self._bulge_at(front) for front in fronts]
        n_chunks = max(1, math.ceil((self.hi - self.lo) / _CHUNK_M))
        self.chunks: list[_Chunk] = []
        for c in range(n_chunks):
            u0 = self.lo + c * _CHUNK_M
            u1 = min(self.hi, u0 + _CHUNK_M)
            points = self.line.clip(u0, u1).points
            xs, ys = [p[0] for p in points], [p[1] for p in points]
            self.chunks.append(
                _Chunk(
                    u0, u1, points, self.local_bulge(u0 - step / 2, u1 + step / 2),
                    (min(xs), min(ys), max(xs), max(ys)),
                )
            )

    def _bulge_at(self, front: float) -> float:
        """Largest distance of the arc ``[front - L, front]`` from its chord."""
        rear = front - self.length
        a, b = self.line.at(rear), self.line.at(front)
        inner = (p for u, p in zip(self.line.us, self.line.points, strict=True) if rear < u < front)
        return max((_point_segment_distance(p, a, b) for p in inner), default=0.0)

    def local_bulge(self, u0: float, u1: float) -> float:
        """Bound on the bulge of every placement whose arc meets ``[u0, u1]`` (fronts in
        ``[u0, u1 + L]``): the largest on the grid one step around, plus a step (moving a
        placement by ``d`` changes its bulge by at most ``d``), or 0 if the grid sees none above
        rounding noise (two straight arcs overlapping by more than a step make a straight union;
        collinear vertices where lanes join are 1e-15 m off their chords)."""
        first = bisect.bisect_left(self.fronts, u0 - self.step)
        last = bisect.bisect_right(self.fronts, u1 + self.length + self.step)
        worst = max(self.placement_bulge[max(0, first - 1) : last + 1], default=0.0)
        return worst + self.step if worst > _STRAIGHT_M else 0.0


def _box_distance(a: Box, b: Box) -> float:
    dx = max(0.0, a[0] - b[2], b[0] - a[2])
    dy = max(0.0, a[1] - b[3], b[1] - a[3])
    return math.hypot(dx, dy)


def _point_polyline_distance(p: Point, points: Sequence[Point]) -> float:
    return min(_point_segment_distance(p, a, b) for a, b in itertools.pairwise(points))


def _capsule_zone(mine: _ZoneLine, other: _ZoneLine, width: float, margin: float) -> Zone | None:
    """The fallback zone of a declared conflict whose footprints never come within the margin:
    the hull of the points of ``mine`` closer to ``other`` than the width, the margin and the two
    local bulges, widened by a step each side; ``None`` if there are none.

    Samples lie ``step`` apart and are counted with half a step of slack, so a point between two
    samples that qualifies makes its nearer sample qualify too (distance is 1-Lipschitz along
    the line); the widening adds a step more.
    """
    step = mine.step
    base = width + margin + step / 2
    near = [
        [
            theirs
            for theirs in other.chunks
            if _box_distance(chunk.box, theirs.box) < base + chunk.bulge_m + theirs.bulge_m
        ]
        for chunk in mine.chunks
    ]

    def qualifies(u: float) -> bool:
        candidates = near[min(len(near) - 1, int((u - mine.lo) / _CHUNK_M))]
        if not candidates:
            return False
        p = mine.line.at(u)
        bulge = mine.local_bulge(u - step / 2, u + step / 2)
        return any(
            _point_polyline_distance(p, theirs.points) < base + bulge + theirs.bulge_m
            for theirs in candidates
        )

    n = math.ceil((mine.hi - mine.lo) / step)
    samples = [min(mine.hi, mine.lo + k * step) for k in range(n + 1)]
    first = next((u for u in samples if qualifies(u)), None)
    if first is None:
        return None
    last = next(u for u in reversed(samples) if qualifies(u))
    return first - step, last + step


# ------------------------------------------------------------------------------ footprints
def _footprint(line: _Line, front: float, length: float, width: float) -> Quad:
    """SUMO's rectangle of a vehicle whose front is at ``front``: front centre on the line,
    heading along the chord from the rear point (``front - length``) to the front, ``length``
    back along it (SUMO's angle is that chord's; the rectangle reaches a little behind the rear
    point on a curve). Corners: front right, front left, rear left, rear right."""
    fx, fy = line.at(front)
    rx, ry = line.at(front - length)
    chord = math.hypot(fx - rx, fy - ry)
    hx, hy = (fx - rx) / chord, (fy - ry) / chord
    nx, ny = hy * width / 2, -hx * width / 2
    bx, by = fx - length * hx, fy - length * hy
    return (
        (fx + nx, fy + ny),
        (fx - nx, fy - ny),
        (bx - nx, by - ny),
        (bx + nx, by + ny),
    )


def _quad_box(quad: Quad) -> Box:
    xs, ys = [p[0] for p in quad], [p[1] for p in quad]
    return min(xs), min(ys), max(xs), max(ys)


Frame = tuple[tuple[float, float, float, float], tuple[float, float, float, float]]
"""A rectangle's two side normals with its own extent along each: ``(nx, ny, lo, hi)``."""


def _frame(quad: Quad) -> Frame:
    """The side normals of a rectangle (of its first two sides) and its extents along them."""
    axes = []
    for k in (0, 1):
        (px, py), (qx, qy) = quad[k], quad[k + 1]
        nx, ny = qy - py, px - qx
        norm = math.hypot(nx, ny)
        nx, ny = nx / norm, ny / norm
        projections = [x * nx + y * ny for x, y in quad]
        axes.append((nx, ny, min(projections), max(projections)))
    return axes[0], axes[1]


def _quads_within(a: Quad, frame_a: Frame, b: Quad, frame_b: Frame, limit: float) -> bool:
    """Whether two rectangles come within ``limit`` of each other (overlapping ones do).

    Separating axes first (the gap of the projections on a side's normal is a lower bound of
    the distance; no gap on any of the four normals means they overlap), then, for disjoint
    rectangles, the exact distance: the closest vertex-edge pair of either.
    """
    overlap = True
    for frame, other in ((frame_a, b), (frame_b, a)):
        for nx, ny, lo, hi in frame:
            projections = [x * nx + y * ny for x, y in other]
            gap = max(min(projections) - hi, lo - max(projections))
            if gap > limit:
                return False
            if gap > 0.0:
                overlap = False
    if overlap:
        return True
    return any(
        _point_segment_distance(p, quad[k], quad[(k + 1) % 4]) <= limit
        for p, quad in itertools.chain(((p, b) for p in a), ((p, a) for p in b))
        for k in range(4)
    )


def _velocity(line: _Line, u: float) -> Point:
    """``d(point)/du`` on the segment of the line holding ``u`` (``u`` strictly inside it)."""
    k = min(max(bisect.bisect_right(line.us, u), 1), len(line.us) - 1)
    du = line.us[k] - line.us[k - 1]
    (ax, ay), (bx, by) = line.points[k - 1], line.points[k]
    return (bx - ax) / du, (by - ay) / du


def _drift(line: _Line, base: float, a: float, b: float, length: float, width: float) -> float:
    """Bound on how far any point of the footprint moves (the point at the same place in the
    rectangle) while its front moves from ``base`` to anywhere in ``[a, b]`` (``base`` one end).

    The front point moves at most its path length ``d_front``; the chord (front minus rear
    point) changes by at most ``d_chord``, the integral of the difference of the two points'
    velocities (0 on a straight stretch: the rectangle only slides), so the heading turns by at
    most ``asin(d_chord / chord)``, which moves a point ``r`` from the front centre by at most
    ``2 r sin(turn / 2)``, ``r`` at most ``hypot(length, width / 2)``. Integrated piecewise,
    cut at the line's vertices under the front and under the rear point.
    """
    cuts = sorted(
        {a, b}
        | {u for u in line.us if a < u < b}
        | {u + length for u in line.us if a < u + length < b}
    )
    d_front = d_chord = 0.0
    for p, q in itertools.pairwise(cuts):
        (fx, fy), (rx, ry) = _velocity(line, (p + q) / 2), _velocity(line, (p + q) / 2 - length)
        d_front += math.hypot(fx, fy) * (q - p)
        d_chord += math.hypot(fx - rx, fy - ry) * (q - p)
    chord = math.dist(line.at(base), line.at(base - length))
    if d_chord >= chord:
        raise ValueError(f"the route turns too sharply at u={base:.2f} m for its footprints")
    turn = math.asin(d_chord / chord)
    return d_front + 2.0 * math.hypot(length, width / 2) * math.sin(turn / 2)


class _Footprints:
    """One slot's footprints at front positions ``lo + k * step`` (and ``hi``) along its extended
    path, each with the bound on how far a footprint whose front lies in its sample's cell (half
    way to each neighbour) is from it, and a coarse grid of their boxes."""

    def __init__(
        self, line: _Line, lo: float, hi: float, length: float, width: float, step: float
    ) -> None:
        if lo - length < line.us[0] or hi > line.us[-1]:
            raise ValueError(
                f"a route covering u in [{line.us[0]:.2f}, {line.us[-1]:.2f}] m is too short for "
                f"footprints with fronts in [{lo:.2f}, {hi:.2f}] m"
            )
        n = int((hi - lo) / step + 1e-9)
        fronts = [lo + k * step for k in range(n + 1)]
        if fronts[-1] < hi - 1e-9:
            fronts.append(hi)
        self.lo, self.hi, self.step = lo, hi, step
        self.fronts = fronts
        self.quads = [_footprint(line, u, length, width) for u in fronts]
        self.boxes = [_quad_box(q) for q in self.quads]
        self.frames = [_frame(q) for q in self.quads]
        mids = [(a + b) / 2 for a, b in itertools.pairwise(fronts)]
        cells = zip([lo, *mids], fronts, [*mids, hi], strict=True)
        self.drift = [
            max(
                _drift(line, u, cell_lo, u, length, width) if cell_lo < u else 0.0,
                _drift(line, u, u, cell_hi, length, width) if u < cell_hi else 0.0,
            )
            for cell_lo, u, cell_hi in cells
        ]
        self.max_drift = max(self.drift)
        self.max_move = max(2.0 * self.max_drift, 1e-6)
        """Bound on how far a footprint is from its neighbouring sample's (both are within
        their drifts of the footprint at the cell boundary between them)."""
        self.group_boxes = [
            _union_box(self.boxes[k : k + _GROUP]) for k in range(0, len(self.boxes), _GROUP)
        ]
        self.grid: dict[tuple[int, int], list[int]] = {}
        for k, box in enumerate(self.boxes):
            for cell in _cells(box, 0.0):
                self.grid.setdefault(cell, []).append(k)


def _union_box(boxes: Sequence[Box]) -> Box:
    return (
        min(b[0] for b in boxes),
        min(b[1] for b in boxes),
        max(b[2] for b in boxes),
        max(b[3] for b in boxes),
    )


def _cells(box: Box, grow: float) -> Iterator[tuple[int, int]]:
    """The :data:`_GRID_M` cells a box grown by ``grow`` meets."""
    x0, y0 = math.floor((box[0] - grow) / _GRID_M), math.floor((box[1] - grow) / _GRID_M)
    x1, y1 = math.floor((box[2] + grow) / _GRID_M), math.floor((box[3] + grow) / _GRID_M)
    return itertools.product(range(x0, x1 + 1), range(y0, y1 + 1))


def _footprint_zone(mine: _Footprints, theirs: _Footprints, margin: float) -> Zone | None:
    """``(min F, max F)`` of the front positions of ``mine`` at which its footprint comes within
    ``margin`` of a footprint of ``theirs``, widened by a step of ``mine`` each side; ``None`` if
    there are none (not yet shifted by the vehicle length).

    A sample counts if its footprint comes within ``margin`` plus both samples' drifts of one of
    ``theirs``'s samples: any footprint of ``theirs`` is within its nearest sample's drift of that
    sample's, and any of ``mine`` within the same of its nearest sample, so every front position
    of ``F`` lies in the cell (half a step around) of a sample that counts. Only ``theirs``'s
    samples in the grid cells near ``mine``'s box are compared, and when ``mine``'s box is
    farther than the largest such limit from the boxes of every group of ``theirs``'s, the
    samples that cannot have come that close yet (a sample's footprint is within
    :attr:`_Footprints.max_move` of its neighbour's) are skipped. Raises ``ValueError`` if ``F``
    reaches an end of the extended path: footprints beyond it could be close too.
    """
    reach = margin + mine.max_drift + theirs.max_drift

    def counts(k: int) -> bool:
        quad, frame, drift = mine.quads[k], mine.frames[k], mine.drift[k]
        x0, y0, x1, y1 = box = mine.boxes[k]
        near = set().union(*(theirs.grid.get(cell, ()) for cell in _cells(box, reach)))
        for m in near:
            limit = margin + drift + theirs.drift[m]
            bx0, by0, bx1, by1 = theirs.boxes[m]
            dx, dy = max(0.0, bx0 - x1, x0 - bx1), max(0.0, by0 - y1, y0 - by1)
            if dx * dx + dy * dy <= limit * limit and _quads_within(
                quad, frame, theirs.quads[m], theirs.frames[m], limit
            ):
                return True
        return False

    def scan(order: Sequence[int]) -> int | None:
        """The first sample of ``order`` that counts, skipping runs that are provably far."""
        t = 0
        while t < len(order):
            k = order[t]
            far = min(_box_distance(mine.boxes[k], group) for group in theirs.group_boxes)
            if far > reach:
                t += math.ceil((far - reach) / mine.max_move)
            elif counts(k):
                return k
            else:
                t += 1
        return None

    n = len(mine.fronts)
    first = scan(range(n))
    if first is None:
        return None
    last = scan(range(n - 1, -1, -1))
    assert last is not None
    if first == 0 or last == n - 1:
        raise ValueError(
            f"footprints still come within {margin} m of a conflicting movement's at the end of "
            f"the extended path (u in [{mine.lo:.2f}, {mine.hi:.2f}] m)"
        )
    return mine.fronts[first] - mine.step, mine.fronts[last] + mine.step


def _zones(
    lines: Sequence[_Line],
    conflicts: Sequence[frozenset[int]],
    internal_length_m: Sequence[float],
    length: float,
    width: float,
    margin: float,
) -> tuple[tuple[tuple[Zone | None, ...], ...], frozenset[tuple[int, int]]]:
    """The zone table (module docstring), and the pairs that got the centre-line fallback."""
    n = len(lines)
    extended = [(-2.0 * length, internal_length_m[i] + 2.0 * length) for i in range(n)]
    mine = [_Footprints(lines[i], *extended[i], length, width, ZONE_STEP_M) for i in range(n)]
    theirs = [_Footprints(lines[i], *extended[i], length, width, SWEEP_STEP_M) for i in range(n)]
    capsule_lines: dict[int, _ZoneLine] = {}

    def capsule_line(i: int) -> _ZoneLine:
        if i not in capsule_lines:
            lo, hi = extended[i]
            capsule_lines[i] = _ZoneLine(lines[i], lo - length, hi, length, ZONE_STEP_M)
        return capsule_lines[i]

    rows = []
    fallback = set()
    for i in range(n):
        row: list[Zone | None] = [None] * n
        for j in sorted(conflicts[i]):
            fronts = _footprint_zone(mine[i], theirs[j], margin)
            if fronts is None:
                fallback.add((i, j))
                zone = _capsule_zone(capsule_line(i), capsule_line(j), width, margin)
                row[j] = zone or (0.0, internal_length_m[i])
            else:
                row[j] = (fronts[0], max(fronts[0], fronts[1] - length))
        rows.append(tuple(row))
    return tuple(rows), frozenset(fallback)


def _parse(
    net_path: Path, vehicle_width_m: float, vehicle_length_m: float, margin_m: float
) -> JunctionConflicts:
    root, junction = _load(net_path)
    junction_type = junction.get("type", "")
    requests = {int(r.get("index", "-1")): r.get("foes", "") for r in junction.iter("request")}
    if not requests:
        raise ValueError(
            f"{net_path}: junction {JUNCTION_ID!r} (type {junction_type!r}) has no foe matrix "
            "(no <request> elements), so its conflicts cannot be read from the network; "
            "cav_core.shield.CONFLICTS is the layout-only fallback"
        )
    lanes = _lanes(net_path, root)
    routes, n_links = _routes(net_path, root, junction, lanes)
    movements = []
    for route in routes:
        internal = _join(*(lanes[lane].shape for lane in route.internal_lanes))
        path = _join(
            _tail(lanes[route.in_lane].shape, vehicle_length_m),
            internal,
            _head(lanes[route.exit_lane].shape, vehicle_length_m),
        )
        movements.append(
            Movement(
                slot=route.slot,
                link_index=route.link_index,
                internal_lanes=route.internal_lanes,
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
    internal_length = tuple(
        sum(lanes[lane].length_m for lane in route.internal_lanes) for route in routes
    )
    table = JunctionConflicts(
        junction_type=junction_type,
        movements=tuple(movements),
        sumo_foes=tuple(frozenset(f) for f in foes_of),
        min_distance_m=tuple(tuple(row) for row in distances),
        vehicle_width_m=vehicle_width_m,
        margin_m=margin_m,
        conflicts=(),
        vehicle_length_m=vehicle_length_m,
        internal_length_m=internal_length,
        approach_length_m=tuple(lanes[route.in_lane].length_m for route in routes),
        zones=(),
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
    lines = [_centre_line(net_path, route, lanes) for route in routes]
    zones, fallback = _zones(
        lines, conflicts, internal_length, vehicle_length_m, vehicle_width_m, margin_m
    )
    return dataclasses.replace(
        table, conflicts=tuple(conflicts), zones=zones, centreline_zone_pairs=fallback
    )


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
    """Movements, SUMO foes, path distances, conflict table and conflict zones of junction ``C``
    of a network (the zones need the vehicle length: they are per parameters, like the rest).

    Raises ``ValueError`` if the network lacks the junction, a slot's connection, its internal
    lanes or a foe matrix, if two lanes of one arm come too close, or if a lane's length differs
    from its shape's (see the module docstring).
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


@functools.lru_cache(maxsize=32)
def _cached_speed_limits(net_path: str) -> tuple[float, ...]:
    path = Path(net_path)
    root, junction = _load(path)
    lanes = _lanes(path, root)
    routes, _ = _routes(path, root, junction, lanes)
    return tuple(min(lanes[lane].speed_mps for lane in route.internal_lanes) for route in routes)


def junction_speed_limits(net_path: Path | str) -> tuple[float, ...]:
    """Per slot (:data:`cav_core.layout.SLOTS` order): the lowest speed limit (m/s) of the
    internal lanes its connection runs through, which SUMO's own drivers keep to in the junction.

    Works on every junction type, ``unregulated`` (the overpass) included: it needs the
    connections only, not the foe matrix. Raises ``ValueError`` if the network lacks the
    junction, a slot's connection or its internal lanes. Cached per resolved path.
    """
    return _cached_speed_limits(str(Path(net_path).resolve()))


def junction_map(net_path: Path | str,
                 vehicle_length_m: float = DEFAULT_VEHICLE_LENGTH_M) -> JunctionMap:
    """The map a V2V CAV carries (:class:`cav_core.junction_map.JunctionMap`): every slot's
    path (:attr:`Movement.path`, whose first point lies one vehicle length before the stop line)
    and the zone table, as :func:`junction_geometry` reads them from the network."""
    geometry = junction_geometry(net_path, vehicle_length_m=vehicle_length_m)
    paths = tuple(
        path_from_points(m.path, -geometry.vehicle_length_m, geometry.internal_length_m[m.slot])
        for m in geometry.movements)
    return JunctionMap(paths, ZoneTable(geometry.zones, geometry.vehicle_length_m))
