"""One agent's observation and action mask from what its vehicle senses about itself.

:func:`observe` is the single implementation the in-process environment, each ROS CAV node and
the bag reader call, so the three compute bit-identical observations and masks from the same
inputs, under the same :class:`~cav_core.spec.CavSpec`:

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
from typing import Protocol

from cav_core.layout import ARM_DIRECTIONS, SLOTS
from cav_core.masks import NOOP_ONLY_MASK, mask_row
from cav_core.spec import CavSpec
from msgs_schema.observation import OBS_DIM, ObservationNormalisation
from msgs_schema.topics import sensed_gap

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


class VehicleReading(Protocol):
    """What a slot vehicle's odometry says about it (:class:`msgs_schema.records.OdomReading`)."""

    @property
    def x_m(self) -> float: ...
    @property
    def y_m(self) -> float: ...
    @property
    def qz(self) -> float: ...
    @property
    def qw(self) -> float: ...
    @property
    def speed_mps(self) -> float: ...


def observe(
    spec: CavSpec, slot: int, reading: VehicleReading | None, front_gap_m: float
) -> tuple[tuple[float, ...], list[int]]:
    """The observation (``OBS_DIM`` entries) and action mask (7 entries, 1: available) of a slot.

    Args:
        spec: the scenario as the CAV knows it.
        slot: the agent slot (fixes the arm and the movement).
        reading: the vehicle's own odometry; ``None`` for an empty slot (zero observation, only
            the no-op available).
        front_gap_m: the forward range reading (leader's rear or held stop line; ``inf``: none);
            taken as the float32 the ``front_gap`` message carries, whoever calls.
    """
    if not 0 <= slot < spec.n_slots:
        raise ValueError(f"slot {slot} is out of range [0, {spec.n_slots})")
    if reading is None:
        return EMPTY_OBSERVATION, NOOP_ONLY_MASK
    gap = sensed_gap(front_gap_m)
    obs = vehicle_observation(
        slot, reading.x_m, reading.y_m, reading.speed_mps, reading.qz, reading.qw,
        spec.junction_entry_m, spec.normalisation, gap,
    )
    mask = mask_row(True, reading.speed_mps, gap, spec.step_length_s, spec.v_max_mps,
                    spec.mask_min_gap_m, spec.stop_margin_m)
    return obs, mask
