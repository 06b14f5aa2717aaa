"""Encode the environment's values into the contract's ROS messages (needs the ROS 2 wheels).

Pure functions over standard message classes; nothing here spins or needs ``rclpy.init()``. The
decoders live in :mod:`msgs_schema.records` (no ROS import) and are re-exported here.
"""

from __future__ import annotations

import math

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped, Point, PoseStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range
from visualization_msgs.msg import Marker, MarkerArray

from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS
from msgs_schema.records import (
    LOOKAHEAD_M,
    CommandError,
    OdomReading,
    StepStatus,
    decode_command,
    decode_front_gap,
    decode_odometry,
    decode_step_status,
    from_time,
)
from msgs_schema.scene import (
    DELETEALL,
    JUNCTION_NS,
    LABEL_HEIGHT_M,
    LABELS_NS,
    LANES_NS,
    ROLE_COLOURS,
    STOP_LINES_NS,
    VEHICLE_HEIGHT_M,
    VEHICLES_NS,
    RoadGeometry,
    VehicleBox,
    fan_triangles,
    label_text,
)
from msgs_schema.topics import JUNCTION_FRAME, STEP_STATUS_NAME

__all__ = [
    "CommandError",
    "OdomReading",
    "StepStatus",
    "VehicleMarkers",
    "decode_command",
    "decode_front_gap",
    "decode_odometry",
    "decode_step_status",
    "encode_clock",
    "encode_command",
    "encode_front_gap",
    "encode_metrics",
    "encode_odometry",
    "encode_pose",
    "encode_road_markers",
    "encode_step_status",
    "from_time",
    "to_time",
]


def to_time(stamp_ns: int) -> Time:
    """Nanoseconds to ``builtin_interfaces/Time``."""
    return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def encode_clock(stamp_ns: int) -> Clock:
    return Clock(clock=to_time(stamp_ns))


def encode_odometry(reading: OdomReading, msg: Odometry | None = None) -> Odometry:
    """Fill ``msg`` (a new message if ``None``; reusing one per topic saves the bridge the
    construction of the covariance arrays every step)."""
    msg = Odometry() if msg is None else msg
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(reading.stamp_ns, 1_000_000_000)
    msg.header.frame_id = JUNCTION_FRAME
    msg.child_frame_id = reading.vehicle_id or ""
    msg.pose.pose.position.x = float(reading.x_m)
    msg.pose.pose.position.y = float(reading.y_m)
    msg.pose.pose.orientation.z = float(reading.qz)
    msg.pose.pose.orientation.w = float(reading.qw)
    msg.twist.twist.linear.x = float(reading.speed_mps)
    return msg


def encode_front_gap(
    stamp_ns: int, vehicle_id: str | None, gap_m: float, msg: Range | None = None
) -> Range:
    """``gap_m`` = ``inf`` for no leader in range; fills ``msg`` if given."""
    msg = Range() if msg is None else msg
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = vehicle_id or ""
    msg.radiation_type = Range.INFRARED
    msg.field_of_view = 0.0
    msg.min_range = 0.0
    msg.max_range = LOOKAHEAD_M
    msg.range = math.inf if gap_m >= LOOKAHEAD_M else float(gap_m)
    return msg


def encode_command(stamp_ns: int, vehicle_id: str, action: int) -> AccelStamped:
    if not 0 <= action < N_ACTIONS:
        raise ValueError(f"action {action} out of range")
    msg = AccelStamped()
    msg.header.stamp = to_time(stamp_ns)
    msg.header.frame_id = vehicle_id
    msg.accel.linear.x = ACCELERATIONS_MPS2[action]
    return msg


def encode_step_status(status: StepStatus) -> DiagnosticArray:
    values = {
        "episode": status.episode,
        "seed": status.seed,
        "step": status.step,
        "reward": repr(float(status.reward)),
        "collisions": status.collisions,
        "terminated": int(status.terminated),
        "truncated": int(status.truncated),
        "run_done": int(status.run_done),
        "late_commands": status.late_commands,
        "invalid_commands": status.invalid_commands,
        "fallback_steps": status.fallback_steps,
    }
    for slot in range(len(status.vehicles)):
        values[f"vehicle_{slot}"] = status.vehicles[slot] or ""
        values[f"applied_{slot}"] = status.applied[slot]
        values[f"fallback_{slot}"] = int(status.fallback[slot])
    msg = DiagnosticArray()
    msg.header.stamp = to_time(status.stamp_ns)
    msg.header.frame_id = JUNCTION_FRAME
    entry = DiagnosticStatus(level=DiagnosticStatus.OK, name=STEP_STATUS_NAME, hardware_id="sumo")
    entry.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    msg.status = [entry]
    return msg


def _stamp(header: object, stamp_ns: int) -> None:
    stamp = header.stamp  # type: ignore[attr-defined]
    stamp.sec, stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    header.frame_id = JUNCTION_FRAME  # type: ignore[attr-defined]


def encode_pose(reading: OdomReading, msg: PoseStamped | None = None) -> PoseStamped:
    """A slot's ``/cav_<i>/pose``: the pose of its odometry (``reading`` of an occupied slot)."""
    msg = PoseStamped() if msg is None else msg
    _stamp(msg.header, reading.stamp_ns)
    msg.pose.position.x = float(reading.x_m)
    msg.pose.position.y = float(reading.y_m)
    msg.pose.orientation.z = float(reading.qz)
    msg.pose.orientation.w = float(reading.qw)
    return msg


def encode_metrics(
    stamp_ns: int, mean_speed_mps: float, mean_fuel_ml_s: float, vehicles: int,
    msg: Vector3Stamped | None = None,
) -> Vector3Stamped:
    """``/intersection/metrics``: ``x`` mean speed, ``y`` mean fuel rate, ``z`` vehicles."""
    msg = Vector3Stamped() if msg is None else msg
    _stamp(msg.header, stamp_ns)
    msg.vector.x = float(mean_speed_mps)
    msg.vector.y = float(mean_fuel_ml_s)
    msg.vector.z = float(vehicles)
    return msg


def _marker(stamp_ns: int, ns: str, marker_id: int, marker_type: int) -> Marker:
    marker = Marker(ns=ns, id=marker_id, type=marker_type, action=Marker.ADD)
    _stamp(marker.header, stamp_ns)
    marker.pose.orientation.w = 1.0
    return marker


def _rgba(marker: Marker, rgb: tuple[int, int, int], alpha: float = 1.0) -> None:
    marker.color.r, marker.color.g, marker.color.b = (c / 255.0 for c in rgb)
    marker.color.a = alpha


def encode_road_markers(road: RoadGeometry, stamp_ns: int) -> MarkerArray:
    """The latched ``/intersection/road`` array: lanes, stop lines, the junction box."""
    markers = []
    for k, lane in enumerate(road.lanes):
        marker = _marker(stamp_ns, LANES_NS, k, Marker.LINE_STRIP)
        marker.scale.x = float(lane.width_m)
        marker.text = lane.lane_id
        marker.points = [Point(x=float(x), y=float(y)) for x, y in lane.points]
        _rgba(marker, (90, 90, 95))
        markers.append(marker)
    stop = _marker(stamp_ns, STOP_LINES_NS, 0, Marker.LINE_LIST)
    stop.scale.x = 0.4
    stop.points = [Point(x=float(x), y=float(y), z=0.02) for seg in road.stop_lines for x, y in seg]
    _rgba(stop, (245, 245, 245))
    markers.append(stop)
    if road.junction_outline:
        fill = _marker(stamp_ns, JUNCTION_NS, 0, Marker.TRIANGLE_LIST)
        fill.scale.x = fill.scale.y = fill.scale.z = 1.0
        fill.points = [Point(x=float(x), y=float(y), z=-0.01)
                       for x, y in fan_triangles(road.junction_outline)]
        _rgba(fill, (70, 70, 75))
        outline = _marker(stamp_ns, JUNCTION_NS, 1, Marker.LINE_STRIP)
        outline.scale.x = 0.2
        closed = [*road.junction_outline, road.junction_outline[0]]
        outline.points = [Point(x=float(x), y=float(y), z=0.03) for x, y in closed]
        _rgba(outline, (200, 200, 60))
        markers += [fill, outline]
    return MarkerArray(markers=markers)


class VehicleMarkers:
    """Builds each state's ``/intersection/markers`` array, reusing its marker objects from
    state to state (building ~60 nested messages anew every step would cost the bridge more than
    filling them)."""

    def __init__(self) -> None:
        self._clear = Marker(action=DELETEALL)
        self._cubes: list[Marker] = []
        self._labels: list[Marker] = []

    def encode(self, stamp_ns: int, boxes: list[VehicleBox]) -> MarkerArray:
        """The array of one state: a ``DELETEALL``, then a cube per box, then a label per slot
        vehicle (with its cube's id)."""
        _stamp(self._clear.header, stamp_ns)
        markers = [self._clear]
        labels = []
        while len(self._cubes) < len(boxes):
            k = len(self._cubes)
            self._cubes.append(_marker(0, VEHICLES_NS, k, Marker.CUBE))
            label = _marker(0, LABELS_NS, k, Marker.TEXT_VIEW_FACING)
            label.scale.z = LABEL_HEIGHT_M
            _rgba(label, (255, 255, 255))
            self._labels.append(label)
        for k, box in enumerate(boxes):
            cube = self._cubes[k]
            _stamp(cube.header, stamp_ns)
            cube.ns = VEHICLES_NS + box.role
            cube.text = box.vehicle_id
            cube.pose.position.x, cube.pose.position.y = float(box.x_m), float(box.y_m)
            cube.pose.position.z = 0.5 * VEHICLE_HEIGHT_M
            cube.pose.orientation.z, cube.pose.orientation.w = float(box.qz), float(box.qw)
            cube.scale.x, cube.scale.y = float(box.length_m), float(box.width_m)
            cube.scale.z = VEHICLE_HEIGHT_M
            _rgba(cube, ROLE_COLOURS[box.role])
            markers.append(cube)
            if box.slot >= 0:
                label = self._labels[k]
                _stamp(label.header, stamp_ns)
                label.text = label_text(box.slot, box.speed_mps)
                label.pose.position.x, label.pose.position.y = float(box.x_m), float(box.y_m)
                label.pose.position.z = VEHICLE_HEIGHT_M + LABEL_HEIGHT_M
                labels.append(label)
        return MarkerArray(markers=markers + labels)
