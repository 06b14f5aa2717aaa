"""Pure decoding of the contract's messages into plain records (no ROS import).

The decoders take any object with the messages' field names, so they read rclpy messages and the
``rosbags`` dataclasses of a recorded bag alike: this is what lets ``training`` decode bags on a
machine without the ROS 2 wheels. The encoders, which build real ROS messages, are in
:mod:`msgs_schema.codec`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from msgs_schema.actions import action_index
from msgs_schema.topics import JUNCTION_FRAME, N_SLOTS, STEP_STATUS_NAME, sensed_gap

LOOKAHEAD_M = 100.0
"""``max_range`` of the ``front_gap`` range reading (the length of an arm)."""


def from_time(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (anything with ``sec`` and ``nanosec``) to nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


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


def decode_front_gap(msg: Any) -> tuple[int, float]:
    """``(stamp_ns, gap_m)``, the gap as float32 gives it (``inf``: none in range)."""
    return from_time(msg.header.stamp), sensed_gap(msg.range)


class CommandError(ValueError):
    """A command that must not reach SUMO; ``reason`` is a short machine-readable tag."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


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
