"""The paper's longitudinal kinematics, as pure functions.

``x(t+1) = x(t) + v(t)*dt + a(t)*dt^2/2`` and ``v(t+1) = v(t) + a(t)*dt`` with the speed clamped to
``[0, v_max]``. When the clamp bites, the acceleration is clamped with it (the paper: accelerations
are "clamped not to surpass the corresponding extremums"): the effective acceleration is the one
that lands the speed on the bound at the end of the step, so the distance is always
``(v(t) + v(t+1)) * dt / 2``. That is exactly SUMO's ballistic update
(``step-method.ballistic``), which is why the environment can hand SUMO the new speed and get the
paper's position back; a scenario test checks that equivalence.
"""

from __future__ import annotations

import math

from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS


def next_speed(speed_mps: float, accel_mps2: float, dt_s: float, v_max_mps: float) -> float:
    """Speed after one step of constant acceleration, clamped to ``[0, v_max]``."""
    return min(max(speed_mps + accel_mps2 * dt_s, 0.0), v_max_mps)


def step_distance(speed_mps: float, accel_mps2: float, dt_s: float, v_max_mps: float) -> float:
    """Distance covered in one step: ``v*dt + a'*dt^2/2`` with ``a'`` the clamped acceleration,
    i.e. the mean of the speeds before and after the step times ``dt``."""
    return 0.5 * (speed_mps + next_speed(speed_mps, accel_mps2, dt_s, v_max_mps)) * dt_s


def apply_action(
    speed_mps: float, action: int, dt_s: float, v_max_mps: float
) -> tuple[float, float]:
    """Return ``(distance_m, new_speed_mps)`` of one step under action index ``action``."""
    if not isinstance(action, int) or isinstance(action, bool) or not 0 <= action < N_ACTIONS:
        raise ValueError(f"action {action!r} is not an index in [0, {N_ACTIONS})")
    if not math.isfinite(speed_mps) or speed_mps < 0:
        raise ValueError(f"speed {speed_mps!r} is not a finite non-negative number")
    accel = ACCELERATIONS_MPS2[action]
    return step_distance(speed_mps, accel, dt_s, v_max_mps), next_speed(
        speed_mps, accel, dt_s, v_max_mps
    )
