"""One agent's observation and action mask from what its vehicle senses about itself.

:func:`observe` is the single implementation the in-process environment, each ROS CAV node and
the bag reader call, so the three compute bit-identical observations and masks from the same
inputs, under the same :class:`~cav_core.spec.CavSpec`:

- position ``x, y`` (front bumper, junction-centred frame, m) and ``speed`` (m/s);
- heading as the ``(z, w)`` components of the yaw quaternion (what ``nav_msgs/Odometry`` carries):
  the environment turns SUMO's angle into them with :func:`yaw_quaternion`, and the observation's
  cos/sin come from them with :func:`heading_unit`, exactly, on both sides;
- the slot (which fixes the arm and the movement) and the junction entry offset of the scenario;
- the forward range reading (``front_gap``, float32 as the message carries it), the mask's input;
- the slot's junction speed limit (:attr:`~cav_core.spec.CavSpec.junction_speed_mps`), which with
  the distance to the stop line gives the mask's speed bound (rule 6 of :mod:`cav_core.masks`,
  :func:`~cav_core.masks.junction_speed_bound`).

The distance to the junction entry and the in-junction flag follow from the position: along the
arm's axis the approach lane ends ``junction_entry_m`` from the centre (10.4 m here, read from the
generated network), so the front bumper is on the approach while its axial coordinate is at least
that, and inside the junction once below it.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Protocol

from cav_core.layout import ARM_DIRECTIONS, SLOTS
from cav_core.masks import NOOP_ONLY_MASK, MaskTable, junction_speed_bound, mask_row
from cav_core.spec import CavSpec
from cav_core.zones import MAX_WAIT_S
from msgs_schema.junction import JunctionView
from msgs_schema.observation import (
    OBS_DIM,
    V2X_OBS_FIELDS,
    V2X_PEER_FIELDS,
    ObservationNormalisation,
)
from msgs_schema.topics import sensed_gap

EMPTY_OBSERVATION: tuple[float, ...] = (0.0,) * OBS_DIM
V2X_EXTRA_DIM = len(V2X_OBS_FIELDS) - OBS_DIM
"""Entries the ``v2x`` layout adds after the paper's (peers, then the road side's own)."""


def heading_from_sumo_angle(angle_deg: float) -> float:
    """SUMO's angle (0 = north, clockwise, degrees) to a heading (0 = east, counter-clockwise,
    radians)."""
    return math.radians(90.0 - angle_deg)


def yaw_quaternion(heading_rad: float) -> tuple[float, float]:
    """``(z, w)`` of the unit quaternion of a rotation by ``heading_rad`` about the vertical."""
    half = 0.5 * heading_rad
    return math.sin(half), math.cos(half)


def sumo_angle_quaternion(angle_deg: float) -> tuple[float, float]:
    """``yaw_quaternion(heading_from_sumo_angle(angle_deg))`` in one call (the same operations in
    the same order, so the same bits): what the environment does for every slot on every step."""
    half = 0.5 * math.radians(90.0 - angle_deg)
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
    bound = junction_speed_bound(
        reading.speed_mps,
        stop_line_distance_m(slot, reading.x_m, reading.y_m, spec.junction_entry_m),
        spec.junction_speed_of(slot),
        spec.step_length_s,
        spec.v_max_mps,
    )
    mask = mask_row(True, reading.speed_mps, gap, spec.step_length_s, spec.v_max_mps,
                    spec.mask_min_gap_m, spec.stop_margin_m, bound)
    return obs, mask


_INF = math.inf
_INPUT_BITS = struct.Struct("6d").pack
"""The exact bits of a slot's inputs: the memo's key (``==`` on floats would take ``-0.0`` for
``0.0``, which divide to different observation entries)."""


class SlotObserver:
    """:func:`observe` for the slots of one spec, with the per-slot constants looked up once and
    the mask memoised (:class:`~cav_core.masks.MaskTable`): the environment's per-step form.

    Why: the environment observes every slot on every step, and the calls, attribute look-ups and
    the float32 round trip of :func:`observe` cost several times its arithmetic. The arithmetic
    here is :func:`vehicle_observation`'s and :func:`stop_line_distance_m`'s, operation for
    operation, and the mask's speed bound is the same :func:`~cav_core.masks.junction_speed_bound`
    of the same stop-line distance, so the results are bit-identical to :func:`observe`
    (``tests/test_env_fast.py`` checks it on random inputs); :func:`observe` stays the
    implementation the CAV nodes and the bag reader call. Each slot also remembers its last inputs
    (bit for bit) and result: a vehicle at rest or cruising with nothing ahead gets the very same
    tuple and list back, which lets the environment reuse its arrays too.
    """

    def __init__(self, spec: CavSpec) -> None:
        if spec.n_slots > len(SLOTS):
            raise ValueError(f"spec has {spec.n_slots} slots, the layout {len(SLOTS)}")
        self.spec = spec
        self._entry_m = spec.junction_entry_m
        self._scale_m = spec.normalisation.position_scale_m
        self._scale_mps = spec.normalisation.speed_scale_mps
        self._axes = [ARM_DIRECTIONS[SLOTS[s].arm] for s in range(spec.n_slots)]
        self._through = [1.0 if SLOTS[s].movement == "through" else 0.0
                         for s in range(spec.n_slots)]
        self._dt_s, self._v_max_mps = spec.step_length_s, spec.v_max_mps
        self._limits: list[float | None] = [
            limit if limit < spec.v_max_mps else None
            for limit in map(spec.junction_speed_of, range(spec.n_slots))
        ]
        """Each slot's junction limit where rule 6 can bind (below ``v_max``), else ``None``: the
        slot's bound is then ``v_max`` (what :func:`junction_speed_bound` returns) and its rows
        share the memo's ``None`` entries."""
        self.masks = MaskTable(
            spec.step_length_s, spec.v_max_mps, spec.mask_min_gap_m, spec.stop_margin_m
        )
        self._last: list[tuple[bytes, tuple[tuple[float, ...], list[int]]] | None] = (
            [None] * spec.n_slots
        )

    def stop_line_distance_m(self, slot: int, x_m: float, y_m: float) -> float:
        """:func:`stop_line_distance_m` of ``slot`` under this spec."""
        dx, dy = self._axes[slot]
        return x_m * dx + y_m * dy - self._entry_m

    def observe(
        self,
        slot: int,
        x_m: float,
        y_m: float,
        qz: float,
        qw: float,
        speed_mps: float,
        front_gap_m: float,
    ) -> tuple[tuple[float, ...], list[int]]:
        """``observe(spec, slot, reading, front_gap_m)`` for an occupied slot whose reading has
        these fields (the mask row is shared: never mutate it)."""
        key = _INPUT_BITS(x_m, y_m, qz, qw, speed_mps, front_gap_m)
        last = self._last[slot]
        if last is not None and last[0] == key:
            return last[1]
        # sensed_gap: float32 round trip, skipped for inf (float32 keeps it).
        gap = front_gap_m if front_gap_m == _INF else sensed_gap(front_gap_m)
        scale = self._scale_m
        to_stop_line = self.stop_line_distance_m(slot, x_m, y_m)
        on_approach = to_stop_line >= 0.0
        obs = (
            x_m / scale,
            y_m / scale,
            speed_mps / self._scale_mps,
            qw * qw - qz * qz,
            2.0 * qw * qz,
            to_stop_line / scale if on_approach else 0.0,
            0.0 if on_approach else 1.0,
            self._through[slot],
            min(gap, scale) / scale,
            1.0,
        )
        limit = self._limits[slot]
        bound = None if limit is None else junction_speed_bound(
            speed_mps, to_stop_line, limit, self._dt_s, self._v_max_mps
        )
        result = obs, self.masks.row(speed_mps, gap, bound)
        self._last[slot] = (key, result)
        return result


# ---------------------------------------------------------------------------------------- V2X
def v2x_entries(
    spec: CavSpec,
    slot: int,
    peers: Sequence[tuple[float, float, float] | None],
    junction: JunctionView,
) -> tuple[float, ...]:
    """The entries the ``v2x`` layout appends to an occupied slot's paper observation
    (:data:`msgs_schema.observation.V2X_OBS_FIELDS`).

    Args:
        spec: the scenario as the CAV knows it.
        slot: the agent's slot ``i``; peer ``k`` (1..7) is slot ``(i + k) mod n``.
        peers: length ``n``, each slot's ``(x, y, speed)`` from its odometry (``None``: empty);
            the agent's own entry is not read.
        junction: the road side's junction state of the same step.
    """
    n = spec.n_slots
    scale_m = spec.normalisation.position_scale_m
    scale_mps = spec.normalisation.speed_scale_mps
    out: list[float] = []
    for k in range(1, n):
        other = (slot + k) % n
        peer = peers[other]
        if peer is None:
            out.extend((0.0,) * len(V2X_PEER_FIELDS))
            continue
        to_line = stop_line_distance_m(other, peer[0], peer[1], spec.junction_entry_m) / scale_m
        out.extend((
            1.0,
            max(-1.0, min(1.0, to_line)),
            peer[2] / scale_mps,
            1.0 if junction.granted[other] else 0.0,
            1.0 if junction.inside[other] else 0.0,
        ))
    rank = junction.rank[slot]
    waits = junction.zone_wait_s
    out.extend((
        1.0 if junction.granted[slot] else 0.0,
        rank / n if rank >= 0 else 1.0,
        junction.clearing_conflicts[slot] / n,
        waits[slot] / MAX_WAIT_S if waits else 0.0,
    ))
    return tuple(out)
