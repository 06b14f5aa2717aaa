"""The action mask, as a pure function of what a CAV senses about itself.

Rule (checked in this order):

1. An empty slot may only take the no-op.
2. An acceleration is available only if the speed after one step, ``v + a*dt``, stays at most
   ``v_max`` (with a 1e-9 tolerance). A deceleration that would take the speed below 0 is
   available only with the stopping rule (5) on, and then only while the vehicle moves: the
   acceleration is clamped with the speed and the vehicle comes to rest at the end of the step
   (the paper: accelerations "clamped not to surpass the corresponding extremums"; see
   :mod:`cav_core.kinematics`). Without rule 5, nothing the mask admits is ever clamped.
3. If the head-to-tail distance to the obstacle ahead is below ``min_gap_m``, only decelerations
   remain (the paper: "when the vehicle approaches the other within the minimal head-to-tail
   distance, it must slow down with available discrete deceleration values").
4. The no-op never leaves the speed bounds, so it is kept whenever no action survives rules 2-3
   and 5 (a vehicle too close to its leader but already at rest cannot brake further); every mask
   thus has at least one available action.
5. Stopping rule (``stop_margin_m`` set; the safety shield of :mod:`cav_core.shield`): an action
   is available only if, after it, full braking (the table's strongest deceleration, ``b``) still
   stops the vehicle at least ``stop_margin_m`` short of the obstacle:
   ``gap - step_distance(v, a) - v'^2 / (2 b) >= stop_margin_m``. Full braking is always kept
   while the vehicle moves (with rule 2 it is then always available): under the ballistic update
   it leaves ``gap - v^2 / (2 b)`` unchanged while ``v >= b*dt``, and lowers it by at most
   ``b*dt^2/8`` (4.4 mm) on the step that brings the vehicle to rest, so a vehicle that could stop
   before the obstacle still can after any step the mask admits. The obstacle is treated as
   standing still (a leader only moves forward, a stop line not at all), which makes the rule
   safe without knowing the obstacle's speed.

The obstacle is whatever the CAV's ``front_gap`` reports: its leader's rear, or the junction's stop
line while the shield has not granted the junction (see :mod:`msgs_schema.topics`). A missing
obstacle is ``front_gap_m = inf``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cav_core.kinematics import next_speed, step_distance
from msgs_schema.actions import ACCELERATIONS_MPS2, NOOP_ACTION

_SPEED_TOLERANCE = 1e-9
NOOP_ONLY_MASK: list[int] = [1 if i == NOOP_ACTION else 0 for i in range(len(ACCELERATIONS_MPS2))]
"""The mask of an empty slot (and the last resort of every mask): only the no-op; shared, never
mutate it."""
MAX_BRAKE_MPS2 = -min(ACCELERATIONS_MPS2)
"""``b`` of the stopping rule: the strongest deceleration of the action table (m/s^2)."""
_FULL_BRAKE = ACCELERATIONS_MPS2.index(-MAX_BRAKE_MPS2)
"""Index of full braking, the action rule 5 always keeps."""


def stopping_slack_m(gap_m: float, speed_mps: float, brake_mps2: float = MAX_BRAKE_MPS2) -> float:
    """How far short of an obstacle ``gap_m`` ahead full braking stops the vehicle (m)."""
    return gap_m - speed_mps * speed_mps / (2.0 * brake_mps2)


def mask_row(
    occupied: bool,
    speed_mps: float,
    front_gap_m: float,
    dt_s: float,
    v_max_mps: float,
    min_gap_m: float,
    stop_margin_m: float | None = None,
) -> list[int]:
    """Availability of the 7 actions of one agent as a plain list (1: available); the rule is
    the module's. Plain Python on purpose: for one vehicle it is several times faster than
    numpy's small-array overhead, and it runs for every slot on every step."""
    if not occupied:
        return NOOP_ONLY_MASK
    if speed_mps != speed_mps or front_gap_m != front_gap_m:  # NaN
        raise ValueError(f"mask inputs must not be NaN (speed={speed_mps}, gap={front_gap_m})")
    low, high = -_SPEED_TOLERANCE, v_max_mps + _SPEED_TOLERANCE
    shielded = stop_margin_m is not None
    too_close = front_gap_m < min_gap_m
    row = []
    for accel in ACCELERATIONS_MPS2:
        after = speed_mps + accel * dt_s
        if accel < 0.0:
            ok = low <= after or (shielded and speed_mps > 0.0)
        else:
            ok = after <= high and not too_close
        row.append(1 if ok else 0)
    # Beyond this gap no action can break rule 5 (a step covers at most v_max*dt and ends at most
    # at v_max), so the per-action check is skipped: most obstacles are that far.
    if stop_margin_m is not None and front_gap_m < (
        v_max_mps * dt_s + v_max_mps * v_max_mps / (2.0 * MAX_BRAKE_MPS2) + stop_margin_m
    ):
        for i, accel in enumerate(ACCELERATIONS_MPS2):
            if not row[i] or i == _FULL_BRAKE:
                continue
            v_next = next_speed(speed_mps, accel, dt_s, v_max_mps)
            after_step = front_gap_m - step_distance(speed_mps, accel, dt_s, v_max_mps)
            if stopping_slack_m(after_step, v_next) < stop_margin_m:
                row[i] = 0
    return row if 1 in row else NOOP_ONLY_MASK


class MaskTable:
    """:func:`mask_row` of occupied slots under one spec, memoised on ``(speed, gap)``.

    Why: the mask is a pure function of the speed and the sensed gap once the spec is fixed, and
    the same pairs come back step after step (vehicles at rest or at the speed limit with nothing
    ahead), so a dict lookup replaces most of the rule's work. The stored rows are the very lists
    :func:`mask_row` returned (shared: never mutate them). Signed zeros need no care: the rule only
    compares and adds its inputs, so ``0.0`` and ``-0.0`` give the same row; NaN is never stored
    (:func:`mask_row` raises on it). The table is emptied when it reaches ``max_size`` entries.
    """

    def __init__(
        self,
        dt_s: float,
        v_max_mps: float,
        min_gap_m: float,
        stop_margin_m: float | None = None,
        max_size: int = 1 << 16,
    ) -> None:
        self._args = (dt_s, v_max_mps, min_gap_m, stop_margin_m)
        self._rows: dict[tuple[float, float], list[int]] = {}
        self._max_size = max_size

    def row(self, speed_mps: float, front_gap_m: float) -> list[int]:
        """``mask_row(True, speed_mps, front_gap_m, *spec values)``."""
        key = (speed_mps, front_gap_m)
        found = self._rows.get(key)
        if found is None:
            found = mask_row(True, speed_mps, front_gap_m, *self._args)
            if len(self._rows) >= self._max_size:
                self._rows.clear()
            self._rows[key] = found
        return found


def action_masks(
    occupied: Sequence[bool],
    speeds_mps: Sequence[float],
    front_gaps_m: Sequence[float],
    dt_s: float,
    v_max_mps: float,
    min_gap_m: float,
    stop_margin_m: float | None = None,
) -> np.ndarray:
    """Availability of the 7 actions for a batch of agents.

    Args:
        occupied: length ``n``, whether each slot holds a vehicle.
        speeds_mps: length ``n``, current speeds (ignored for empty slots).
        front_gaps_m: length ``n``, head-to-tail distance to the obstacle ahead (``inf``: none).
        stop_margin_m: the stopping rule's margin (rule 5); ``None`` turns rules 5 and the
            clamped decelerations of rule 2 off (the paper's mask alone).

    Returns:
        shape ``(n, N_ACTIONS)``, int8, 1 where the action is available.

    One :func:`mask_row` per agent.
    """
    rows = [
        mask_row(present, speed, gap, dt_s, v_max_mps, min_gap_m, stop_margin_m)
        for present, speed, gap in zip(occupied, speeds_mps, front_gaps_m, strict=True)
    ]
    return np.array(rows, dtype=np.int8).reshape(len(rows), len(ACCELERATIONS_MPS2))


def action_mask(
    occupied: bool,
    speed_mps: float,
    front_gap_m: float,
    dt_s: float,
    v_max_mps: float,
    min_gap_m: float,
    stop_margin_m: float | None = None,
) -> np.ndarray:
    """Availability of the 7 actions for one agent, shape ``(N_ACTIONS,)``, int8."""
    return action_masks(
        [occupied],
        [speed_mps],
        [front_gap_m],
        dt_s,
        v_max_mps,
        min_gap_m,
        stop_margin_m,
    )[0]
