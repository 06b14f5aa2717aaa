"""What a viewer draws, as plain records: vehicles as boxes and the static road (no ROS import).

The bridge fills these records from SUMO (:mod:`sim_bridge.scene`) and :mod:`msgs_schema.codec`
turns them into ``visualization_msgs/MarkerArray`` messages (the layout of the topics is in
:mod:`msgs_schema.topics`); the decoders here read such messages back, from rclpy or from a bag's
``rosbags`` dataclasses alike (they only use field names), which is how ``cav-bag render`` draws
an episode from a bag alone. Marker type and action numbers are the ones of
``visualization_msgs/Marker`` (a test checks them against the installed interface).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from msgs_schema.junction import DEFERRED, GRANTED, HELD, INSIDE
from msgs_schema.records import from_time

CUBE, LINE_STRIP, LINE_LIST, TEXT_VIEW_FACING, TRIANGLE_LIST = 1, 4, 5, 9, 11
"""``visualization_msgs/Marker`` types used here."""
ADD, DELETEALL = 0, 3
"""``visualization_msgs/Marker`` actions used here."""

HUMAN, CAV, FALLBACK = "human", "cav", "fallback"
ROLES: tuple[str, ...] = (HUMAN, CAV, HELD, GRANTED, INSIDE, DEFERRED, FALLBACK)
"""What a vehicle's colour says: a human driver (no agent slot); a slot vehicle without a road
side (``cav``), or the road side's state of its slot; ``fallback``: the safe fallback drove it."""
ROLE_COLOURS: dict[str, tuple[int, int, int]] = {
    HUMAN: (150, 150, 160),
    CAV: (40, 120, 255),
    HELD: (230, 40, 40),
    GRANTED: (40, 200, 70),
    INSIDE: (40, 120, 255),
    DEFERRED: (170, 80, 230),
    FALLBACK: (255, 150, 0),
}
"""RGB (0-255) of each role: grey humans, blue CAVs driving (inside the junction), red held at
their stop line, green granted, purple left to SUMO until taken over, orange on the fallback."""

VEHICLES_NS = "vehicles/"
"""Namespace prefix of the vehicle boxes: ``vehicles/<role>`` (a viewer can hide a role)."""
LABELS_NS = "labels"
LANES_NS, STOP_LINES_NS, JUNCTION_NS = "lanes", "stop_lines", "junction"
VEHICLE_HEIGHT_M = 1.5
LABEL_HEIGHT_M = 1.8
"""Text height of a slot label (``scale.z`` of a ``TEXT_VIEW_FACING`` marker), m."""
_LABEL = re.compile(r"^(\d+): (-?[0-9.]+) m/s$")


def role_of(slot: int, junction_state: str | None, fallback: bool) -> str:
    """The role of a vehicle: ``slot`` -1 for one holding no agent slot, ``junction_state`` the
    road side's state of its slot (``None`` without a road side)."""
    if slot < 0:
        return HUMAN
    if fallback:
        return FALLBACK
    return junction_state if junction_state in (HELD, GRANTED, INSIDE, DEFERRED) else CAV


@dataclass(frozen=True)
class VehicleBox:
    """One vehicle as a viewer draws it: a ``length_m`` x ``width_m`` box centred on
    ``(x_m, y_m)`` (frame ``junction``), yawed by the quaternion ``(0, 0, qz, qw)`` of its driving
    direction. ``slot`` -1: a human driver. ``speed_mps`` is NaN when it is not known (decoded
    humans: only slot labels carry a speed)."""

    vehicle_id: str
    slot: int
    role: str
    x_m: float
    y_m: float
    qz: float
    qw: float
    length_m: float
    width_m: float
    speed_mps: float = math.nan

    def heading(self) -> tuple[float, float]:
        """``(cos, sin)`` of the driving direction."""
        return self.qw * self.qw - self.qz * self.qz, 2.0 * self.qw * self.qz

    def front(self) -> tuple[float, float]:
        """The front bumper's midpoint (what SUMO and the odometry call the position)."""
        c, s = self.heading()
        return self.x_m + 0.5 * self.length_m * c, self.y_m + 0.5 * self.length_m * s

    def corners(self) -> list[tuple[float, float]]:
        """The box's corners: front left, front right, rear right, rear left."""
        c, s = self.heading()
        hl, hw = 0.5 * self.length_m, 0.5 * self.width_m
        return [
            (self.x_m + sx * hl * c - sy * hw * s, self.y_m + sx * hl * s + sy * hw * c)
            for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))
        ]


def box_from_front(
    vehicle_id: str, slot: int, role: str, front_xy: tuple[float, float], qz: float, qw: float,
    length_m: float, width_m: float, speed_mps: float = math.nan,
) -> VehicleBox:
    """The box of a vehicle whose front bumper is at ``front_xy`` (SUMO's position)."""
    c, s = qw * qw - qz * qz, 2.0 * qw * qz
    x, y = front_xy
    return VehicleBox(vehicle_id, slot, role, x - 0.5 * length_m * c, y - 0.5 * length_m * s,
                      qz, qw, length_m, width_m, speed_mps)


def label_text(slot: int, speed_mps: float) -> str:
    """A slot vehicle's label: its slot and its speed."""
    return f"{slot}: {speed_mps:.1f} m/s"


@dataclass(frozen=True)
class Lane:
    """One lane: its centre line (frame ``junction``, m) and width."""

    lane_id: str
    points: tuple[tuple[float, float], ...]
    width_m: float


@dataclass(frozen=True)
class RoadGeometry:
    """The static road: lanes, a stop line across the end of every incoming lane, and the
    junction box's outline (closed: the last point is not repeated)."""

    lanes: tuple[Lane, ...]
    stop_lines: tuple[tuple[tuple[float, float], tuple[float, float]], ...]
    junction_outline: tuple[tuple[float, float], ...]


def fan_triangles(outline: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """A polygon's fill as triangles (three points each) fanned from its centroid (exact for the
    star-shaped junction boxes SUMO builds)."""
    n = len(outline)
    cx = sum(p[0] for p in outline) / n
    cy = sum(p[1] for p in outline) / n
    points: list[tuple[float, float]] = []
    for k in range(n):
        points += [(cx, cy), outline[k], outline[(k + 1) % n]]
    return points


@dataclass(frozen=True)
class VehicleFrame:
    """The vehicles of one ``/intersection/markers`` message."""

    stamp_ns: int
    boxes: tuple[VehicleBox, ...]


def decode_vehicle_markers(msg: Any) -> VehicleFrame:
    """The boxes of one state's marker array (speeds from the slot labels), stamped with its
    markers' stamp (a ``MarkerArray`` has no header of its own; the leading ``DELETEALL`` carries
    the state's stamp even on an empty road); ``ValueError`` if a marker is malformed or the
    markers disagree on the stamp."""
    if not msg.markers:
        raise ValueError("a vehicle marker array without markers (expected a DELETEALL first)")
    stamp = from_time(msg.markers[0].header.stamp)
    cubes: dict[int, Any] = {}
    speeds: dict[int, tuple[int, float]] = {}
    for marker in msg.markers:
        if from_time(marker.header.stamp) != stamp:
            raise ValueError("the markers of one state carry different stamps")
        if marker.action == DELETEALL:
            continue
        if marker.ns.startswith(VEHICLES_NS) and marker.type == CUBE:
            cubes[marker.id] = marker
        elif marker.ns == LABELS_NS and marker.type == TEXT_VIEW_FACING:
            match = _LABEL.match(marker.text)
            if match is None:
                raise ValueError(f"slot label {marker.text!r} is not '<slot>: <speed> m/s'")
            speeds[marker.id] = (int(match.group(1)), float(match.group(2)))
    boxes = []
    for marker_id, cube in cubes.items():
        role = cube.ns[len(VEHICLES_NS):]
        if role not in ROLES:
            raise ValueError(f"vehicle marker {cube.text!r} has an unknown role {role!r}")
        slot, speed = speeds.get(marker_id, (-1, math.nan))
        o = cube.pose.orientation
        boxes.append(VehicleBox(cube.text, slot, role, cube.pose.position.x, cube.pose.position.y,
                                o.z, o.w, cube.scale.x, cube.scale.y, speed))
    return VehicleFrame(stamp, tuple(boxes))


def decode_road_markers(msg: Any) -> RoadGeometry:
    """The road of an ``/intersection/road`` marker array."""
    lanes, stop_lines = [], []
    outline: tuple[tuple[float, float], ...] = ()
    for marker in msg.markers:
        points = tuple((p.x, p.y) for p in marker.points)
        if marker.ns == LANES_NS and marker.type == LINE_STRIP:
            lanes.append(Lane(marker.text, points, marker.scale.x))
        elif marker.ns == STOP_LINES_NS and marker.type == LINE_LIST:
            stop_lines += [(points[k], points[k + 1]) for k in range(0, len(points) - 1, 2)]
        elif marker.ns == JUNCTION_NS and marker.type == LINE_STRIP:
            outline = points[:-1] if len(points) > 1 and points[0] == points[-1] else points
    return RoadGeometry(tuple(lanes), tuple(stop_lines), outline)
