"""Encode the environment's values into the contract's ROS messages (needs the ROS 2 wheels).

Pure functions over standard message classes; nothing here spins or needs ``rclpy.init()``. The
decoders live in :mod:`msgs_schema.records` (no ROS import) and are re-exported here.
"""

from __future__ import annotations

import math

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range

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
from msgs_schema.topics import JUNCTION_FRAME, STEP_STATUS_NAME

__all__ = [
    "CommandError",
    "OdomReading",
    "StepStatus",
    "decode_command",
    "decode_front_gap",
    "decode_odometry",
    "decode_step_status",
    "encode_clock",
    "encode_command",
    "encode_front_gap",
    "encode_odometry",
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
