"""The paper's longitudinal kinematics, as pure functions.

``x(t+1) = x(t) + v(t)*dt + a(t)*dt^2/2`` and ``v(t+1) = v(t) + a(t)*dt`` with the speed clamped to
``[0, v_max]``. When the clamp bites, the vehicle reaches the bound part-way through the step and
holds it for the rest, so the distance is that of the exact piecewise motion. SUMO's ballistic
update (``step-method.ballistic``) integrates the same way, which is why the environment can hand
SUMO the new speed and get the paper's position back; a scenario test checks that equivalence.
"""

from __future__ import annotations

import math

from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS


def next_speed(speed_mps: float, accel_mps2: float, dt_s: float, v_max_mps: float) -> float:
    """Speed after one step of constant acceleration, clamped to ``[0, v_max]``."""
    return min(max(speed_mps + accel_mps2 * dt_s, 0.0), v_max_mps)


def step_distance(speed_mps: float, accel_mps2: float, dt_s: float, v_max_mps: float) -> float:
    """Distance covered in one step: ``v*dt + a*dt^2/2`` until a speed bound is reached."""
    unclamped = speed_mps + accel_mps2 * dt_s
    if 0.0 <= unclamped <= v_max_mps or accel_mps2 == 0.0:
        return speed_mps * dt_s + 0.5 * accel_mps2 * dt_s * dt_s
    bound = 0.0 if unclamped < 0.0 else v_max_mps
    t_hit = (bound - speed_mps) / accel_mps2  # in [0, dt)
    return speed_mps * t_hit + 0.5 * accel_mps2 * t_hit * t_hit + bound * (dt_s - t_hit)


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
