"""The action mask, as a pure function of what a CAV senses about itself.

Rule (checked in this order):

1. An empty slot may only take the no-op.
2. An action is available only if the speed after one step, ``v + a*dt``, stays inside
   ``[0, v_max]`` (with a 1e-9 tolerance): nothing the mask admits is ever clamped.
3. If the head-to-tail distance to the leader is below ``min_gap_m``, only decelerations remain
   (the paper: "when the vehicle approaches the other within the minimal head-to-tail distance, it
   must slow down with available discrete deceleration values").
4. The no-op never leaves the speed bounds, so it is kept whenever no action survives rules 2-3
   (a vehicle too close to its leader but already slower than ``1.5 m/s^2 * dt`` cannot brake
   further without reversing); every mask thus has at least one available action.

A missing leader is ``front_gap_m = inf``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from msgs_schema.actions import ACCELERATIONS_MPS2, NOOP_ACTION

_SPEED_TOLERANCE = 1e-9
_NOOP_ONLY = [1 if i == NOOP_ACTION else 0 for i in range(len(ACCELERATIONS_MPS2))]


def action_masks(
    occupied: Sequence[bool],
    speeds_mps: Sequence[float],
    front_gaps_m: Sequence[float],
    dt_s: float,
    v_max_mps: float,
    min_gap_m: float,
) -> np.ndarray:
    """Availability of the 7 actions for a batch of agents.

    Args:
        occupied: length ``n``, whether each slot holds a vehicle.
        speeds_mps: length ``n``, current speeds (ignored for empty slots).
        front_gaps_m: length ``n``, head-to-tail distance to the leader (``inf``: none).

    Returns:
        shape ``(n, N_ACTIONS)``, int8, 1 where the action is available.

    Plain Python on purpose: for 8 agents it is several times faster than numpy's small-array
    overhead, and it runs on every environment step.
    """
    low, high = -_SPEED_TOLERANCE, v_max_mps + _SPEED_TOLERANCE
    rows = []
    for present, speed, gap in zip(occupied, speeds_mps, front_gaps_m, strict=True):
        if not present:
            rows.append(_NOOP_ONLY)
            continue
        if speed != speed or gap != gap:  # NaN
            raise ValueError(f"mask inputs must not be NaN (speed={speed}, gap={gap})")
        too_close = gap < min_gap_m
        row = [
            1 if low <= speed + accel * dt_s <= high and (accel < 0.0 or not too_close) else 0
            for accel in ACCELERATIONS_MPS2
        ]
        rows.append(row if 1 in row else _NOOP_ONLY)
    return np.array(rows, dtype=np.int8).reshape(len(rows), len(ACCELERATIONS_MPS2))


def action_mask(
    occupied: bool,
    speed_mps: float,
    front_gap_m: float,
    dt_s: float,
    v_max_mps: float,
    min_gap_m: float,
) -> np.ndarray:
    """Availability of the 7 actions for one agent, shape ``(N_ACTIONS,)``, int8."""
    return action_masks(
        [occupied],
        [speed_mps],
        [front_gap_m],
        dt_s,
        v_max_mps,
        min_gap_m,
    )[0]
