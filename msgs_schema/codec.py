"""Encode and decode between the environment's values and the contract's messages.

Pure functions over standard message classes; nothing here spins or needs ``rclpy.init()``. The
decoders accept any object with the messages' field names, so they read rclpy messages and the
``rosbags`` dataclasses of a recorded bag alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range

from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS, action_index
from msgs_schema.topics import JUNCTION_FRAME, N_SLOTS, STEP_STATUS_NAME, sensed_gap

LOOKAHEAD_M = 100.0


def to_time(stamp_ns: int) -> Time:
    return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def from_time(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def encode_clock(stamp_ns: int) -> Clock:
    return Clock(clock=to_time(stamp_ns))


@dataclass(frozen=True)
class OdomReading:
    """What a CAV knows about itself at one state (``vehicle_id`` ``None``: empty slot)."""

    stamp_ns: int
    vehicle_id: str | None
    x_m: float = 0.0
    y_m: float = 0.0
    qz: float = 0.0
    qw: float = 0.0
    speed_mps: float = 0.0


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


def decode_odometry(msg: Any) -> OdomReading:
    if msg.header.frame_id != JUNCTION_FRAME:
        raise ValueError(f"odometry in frame {msg.header.frame_id!r}, expected {JUNCTION_FRAME!r}")
    stamp = from_time(msg.header.stamp)
    if not msg.child_frame_id:
        return OdomReading(stamp, None)
    pose = msg.pose.pose
    return OdomReading(
        stamp,
        msg.child_frame_id,
        pose.position.x,
        pose.position.y,
        pose.orientation.z,
        pose.orientation.w,
        msg.twist.twist.linear.x,
    )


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


def decode_front_gap(msg: Any) -> tuple[int, float]:
    """``(stamp_ns, gap_m)``, the gap as float32 gives it (``inf``: none in range)."""
    return from_time(msg.header.stamp), sensed_gap(msg.range)


class CommandError(ValueError):
    """A command that must not reach SUMO; ``reason`` is a short machine-readable tag."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode_command(stamp_ns: int, vehicle_id: str, action: int) -> AccelStamped:
    if not 0 <= action < N_ACTIONS:
        raise ValueError(f"action {action} out of range")
    msg = AccelStamped()
    msg.header.stamp = to_time(stamp_ns)
    msg.header.frame_id = vehicle_id
    msg.accel.linear.x = ACCELERATIONS_MPS2[action]
    return msg


def decode_command(msg: Any, expected_stamp_ns: int, expected_vehicle: str | None) -> int:
    """The action index of a command for the state ``expected_stamp_ns`` of vehicle
    ``expected_vehicle``; raises :class:`CommandError` with reason ``stale`` (answers an older
    state), ``future`` (a state not yet published), ``vehicle`` (commands another vehicle),
    ``level`` (not exactly one of the 7 levels, NaN or infinite) or ``components`` (a non-zero
    component other than ``linear.x``)."""
    stamp = from_time(msg.header.stamp)
    if stamp < expected_stamp_ns:
        raise CommandError("stale", f"stamp {stamp} < current {expected_stamp_ns}")
    if stamp > expected_stamp_ns:
        raise CommandError("future", f"stamp {stamp} > current {expected_stamp_ns}")
    if expected_vehicle is None or msg.header.frame_id != expected_vehicle:
        raise CommandError(
            "vehicle", f"commands {msg.header.frame_id!r}, slot holds {expected_vehicle!r}"
        )
    linear, angular = msg.accel.linear, msg.accel.angular
    others = (linear.y, linear.z, angular.x, angular.y, angular.z)
    if any(v != 0.0 for v in others):  # NaN != 0 too
        raise CommandError("components", f"non-zero components {others}")
    try:
        return action_index(linear.x)
    except ValueError as exc:
        raise CommandError("level", str(exc)) from None


@dataclass(frozen=True)
class StepStatus:
    """The per-state record of ``/intersection/step`` (see :mod:`msgs_schema.topics`)."""

    stamp_ns: int
    episode: int
    seed: int
    step: int
    reward: float
    collisions: int
    terminated: bool
    truncated: bool
    run_done: bool
    vehicles: tuple[str | None, ...]
    applied: tuple[int, ...]
    fallback: tuple[bool, ...]
    late_commands: int = 0
    invalid_commands: int = 0
    fallback_steps: int = 0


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


def decode_step_status(msg: Any, n_slots: int = N_SLOTS) -> StepStatus:
    entries = [s for s in msg.status if s.name == STEP_STATUS_NAME]
    if len(entries) != 1:
        raise ValueError(f"expected one {STEP_STATUS_NAME!r} status, got {len(entries)}")
    values = {kv.key: kv.value for kv in entries[0].values}
    try:
        return StepStatus(
            stamp_ns=from_time(msg.header.stamp),
            episode=int(values["episode"]),
            seed=int(values["seed"]),
            step=int(values["step"]),
            reward=float(values["reward"]),
            collisions=int(values["collisions"]),
            terminated=values["terminated"] == "1",
            truncated=values["truncated"] == "1",
            run_done=values["run_done"] == "1",
            vehicles=tuple(values[f"vehicle_{i}"] or None for i in range(n_slots)),
            applied=tuple(int(values[f"applied_{i}"]) for i in range(n_slots)),
            fallback=tuple(values[f"fallback_{i}"] == "1" for i in range(n_slots)),
            late_commands=int(values["late_commands"]),
            invalid_commands=int(values["invalid_commands"]),
            fallback_steps=int(values["fallback_steps"]),
        )
    except KeyError as exc:
        raise ValueError(f"step status lacks field {exc}") from None
