"""One agent's observation and mask inputs from what its vehicle senses about itself.

This is the single implementation both the in-process environment and each ROS CAV node use, so
the two compute bit-identical observations from the same inputs:

- position ``x, y`` (front bumper, junction-centred frame, m) and ``speed`` (m/s);
- heading as the ``(z, w)`` components of the yaw quaternion (what ``nav_msgs/Odometry`` carries):
  the environment turns SUMO's angle into them with :func:`yaw_quaternion`, and the observation's
  cos/sin come from them with :func:`heading_unit`, exactly, on both sides;
- the slot (which fixes the arm and the movement) and the junction entry offset of the scenario;
- the forward range reading (``front_gap``, float32 as the message carries it), the mask's input.

The distance to the junction entry and the in-junction flag follow from the position: along the
arm's axis the approach lane ends ``junction_entry_m`` from the centre (10.4 m here, read from the
generated network), so the front bumper is on the approach while its axial coordinate is at least
that, and inside the junction once below it.
"""

from __future__ import annotations

import math

from msgs_schema.observation import OBS_DIM, ObservationNormalisation
from sim_bridge.layout import ARM_DIRECTIONS, SLOTS

EMPTY_OBSERVATION: tuple[float, ...] = (0.0,) * OBS_DIM


def heading_from_sumo_angle(angle_deg: float) -> float:
    """SUMO's angle (0 = north, clockwise, degrees) to a heading (0 = east, counter-clockwise,
    radians)."""
    return math.radians(90.0 - angle_deg)


def yaw_quaternion(heading_rad: float) -> tuple[float, float]:
    """``(z, w)`` of the unit quaternion of a rotation by ``heading_rad`` about the vertical."""
    half = 0.5 * heading_rad
    return math.sin(half), math.cos(half)


def heading_unit(qz: float, qw: float) -> tuple[float, float]:
    """``(cos, sin)`` of the heading encoded by a yaw quaternion ``(0, 0, qz, qw)``."""
    return qw * qw - qz * qz, 2.0 * qw * qz


def stop_line_distance_m(slot: int, x_m: float, y_m: float, junction_entry_m: float) -> float:
    """Front bumper to the end of the slot's approach lane, along the arm's axis (m); negative once
    the front is inside the junction."""
    dx, dy = ARM_DIRECTIONS[SLOTS[slot].arm]
    return x_m * dx + y_m * dy - junction_entry_m


def vehicle_observation(
    slot: int,
    x_m: float,
    y_m: float,
    speed_mps: float,
    qz: float,
    qw: float,
    junction_entry_m: float,
    norm: ObservationNormalisation,
    obstacle_gap_m: float,
) -> tuple[float, ...]:
    """The 10 observation entries of a slot vehicle (layout: :mod:`msgs_schema.observation`).

    ``obstacle_gap_m`` is the sensed (float32) ``front_gap``, ``inf`` for nothing ahead."""
    info = SLOTS[slot]
    to_stop_line = stop_line_distance_m(slot, x_m, y_m, junction_entry_m)
    on_approach = to_stop_line >= 0.0
    cos_h, sin_h = heading_unit(qz, qw)
    return (
        x_m / norm.position_scale_m,
        y_m / norm.position_scale_m,
        speed_mps / norm.speed_scale_mps,
        cos_h,
        sin_h,
        to_stop_line / norm.position_scale_m if on_approach else 0.0,
        0.0 if on_approach else 1.0,
        1.0 if info.movement == "through" else 0.0,
        min(obstacle_gap_m, norm.position_scale_m) / norm.position_scale_m,
        1.0,
    )
