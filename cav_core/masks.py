"""The action mask, as a pure function of what a CAV senses about itself.

Rule (checked in this order):

1. An empty slot may only take the no-op.
2. An acceleration is available only if the speed after one step, ``v + a*dt``, stays at most
   ``v_max`` (with a 1e-9 tolerance; rule 6 lowers this bound near and inside the junction). A
   deceleration that would take the speed below 0 is available only with the stopping rule (5)
   on, and then only while the vehicle moves: the acceleration is clamped with the speed and the
   vehicle comes to rest at the end of the step (the paper: accelerations "clamped not to surpass
   the corresponding extremums"; see :mod:`cav_core.kinematics`). Without rule 5, nothing the
   mask admits is ever clamped.
3. If the head-to-tail distance to the obstacle ahead is below ``min_gap_m``, only decelerations
   remain (the paper: "when the vehicle approaches the other within the minimal head-to-tail
   distance, it must slow down with available discrete deceleration values").
4. The no-op never leaves the speed bounds of rule 2, so it is kept whenever no action survives
   rules 2-3, 5 and 6 (a vehicle too close to its leader but already at rest cannot brake
   further); every mask thus has at least one available action.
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

6. Junction speed rule (the slot's junction limit ``v_j`` set and below ``v_max``; SUMO's
   speed on the junction's internal lanes, 9.26 m/s for the left turns here): the speed the
   vehicle may have after the step is capped at the limit of the lane it is on or will enter
   within its braking distance. Let ``d`` be the distance of its front to the stop line
   (:func:`cav_core.observe.stop_line_distance_m`, negative once inside the junction; the slot
   vehicle is released when its front reaches its exit edge, so ``d < 0`` is the whole internal
   stretch) and ``b`` full braking as in rule 5.

   - Inside (``d < 0``): the speed after the step must stay at most ``v_j``.
   - Before the line: after the step, full braking must still bring the speed down to ``v_j`` by
     the line, ``v'^2 <= v_j^2 + 2 b (d - s)``, where the step covers ``s = (v + v') dt / 2`` (the
     ballistic update, clamped or not: :func:`cav_core.kinematics.step_distance`). With
     ``h = b dt / 2`` that is ``v'^2 + 2 h v' - (v_j^2 + 2 b d - 2 h v) <= 0``, whose left side
     grows with ``v' >= 0``, so it holds exactly for ``v'`` up to the positive root::

         u(v, d) = -h + sqrt(h^2 + v_j^2 + 2 b d - 2 h v)

     (a negative radicand, a vehicle far above the curve close to the line, admits no
     ``v' >= 0``: ``u = -h``, only full braking is left).

   ``min(v_max, u)`` (``min(v_max, v_j)`` inside) replaces ``v_max`` as rule 2's upper speed
   bound (:func:`junction_speed_bound`): the accelerations and the no-op are available only if
   they keep it. Unlike ``v_max``, the bound also applies to the decelerations, except full
   braking, which stays available whenever rule 2 admits it (as in rule 5): a milder deceleration
   than the curve needs would let the vehicle into the turn too fast, which is exactly what the
   rule is there to prevent.

   Why full braking is enough: write ``G(v, d) = v_j^2 + 2 b d - v^2`` (the vehicle is on or below
   the braking curve while ``G >= 0``). Full braking from ``v >= b dt`` gives ``v' = v - b dt`` and
   ``v^2 - v'^2 = (v - v') (v + v') = b dt (v + v') = 2 b s``, so ``G(v', d - s) = G(v, d)``:
   exactly preserved. Every other action the rule admits ends with ``v' <= u``, i.e. with
   ``G(v', d - s) >= 0`` too (to the 1e-9 tolerance). So a vehicle on or below the curve always
   keeps an action that keeps it there: full braking, or below ``b dt`` (0.35 m/s, where full
   braking is clamped and without rule 5 not available) the no-op, since its condition
   ``v^2 + 2 b dt v <= v_j^2 + 2 b d`` then holds (``v^2 + 2 b dt v < 3 (b dt)^2 <= v_j^2`` for any
   limit of at least 0.61 m/s). When a step takes its front over the line (``d' = d - s < 0``),
   it does so with ``v'^2 <= v_j^2 + 2 b d' < v_j^2``: it enters the junction at most at ``v_j``,
   where the inside rule keeps it (the no-op then keeps the bound). A vehicle above the curve
   (``G < 0``: taken over from SUMO's driving or from a lane without the limit going too fast)
   keeps only decelerations, and only full braking: for any other action ``v' > v - b dt`` and
   ``G(v', d - s) = G(v, d) + (v + v') (v - v' - b dt) < G(v, d) < 0``, so ``v' > u``; full
   braking keeps its excess ``-G`` constant, the least the action table allows. Inside the
   junction above ``v_j`` it is the same: only the decelerations that end at or below ``v_j``, and
   full braking. Rule 5 applies unchanged on top: both rules always keep full braking, so
   together they do too, and rule 4's no-op still closes the list.

The obstacle is whatever the CAV's ``front_gap`` reports: its leader's rear, or the junction's stop
line while the shield has not granted the junction (see :mod:`msgs_schema.topics`). A missing
obstacle is ``front_gap_m = inf``.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from typing import TYPE_CHECKING

import numpy as np

from cav_core.kinematics import next_speed, step_distance
from msgs_schema.actions import ACCELERATIONS_MPS2, NOOP_ACTION
from msgs_schema.topics import sensed_gap

if TYPE_CHECKING:
    from cav_core.spec import CavSpec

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


def junction_speed_bound(
    speed_mps: float,
    to_stop_line_m: float,
    junction_speed_mps: float,
    dt_s: float,
    v_max_mps: float,
    brake_mps2: float = MAX_BRAKE_MPS2,
) -> float:
    """Upper bound of the speed after the step under rule 6 (m/s), ``v_max`` where it does not bind.

    ``to_stop_line_m`` is the front's distance to the slot's stop line (negative inside the
    junction), ``junction_speed_mps`` the slot's junction limit ``v_j`` (``inf``: none). Inside the
    junction the bound is ``min(v_max, v_j)``; before the line it is ``min(v_max, u)`` with
    ``u = -h + sqrt(h^2 + v_j^2 + 2 b d - 2 h v)``, ``h = b dt / 2``: the largest ``v'`` from which
    full braking still reaches ``v_j`` by the line after a step from ``v`` to ``v'`` (the module
    docstring derives it). The one implementation of the bound: :func:`cav_core.observe.observe`
    and :class:`cav_core.observe.SlotObserver` both call it, so their masks agree bit for bit.
    """
    if junction_speed_mps >= v_max_mps:
        return v_max_mps
    if to_stop_line_m < 0.0:
        return junction_speed_mps
    half = 0.5 * brake_mps2 * dt_s
    radicand = (
        half * half
        + junction_speed_mps * junction_speed_mps
        + 2.0 * brake_mps2 * to_stop_line_m
        - 2.0 * half * speed_mps
    )
    root = -half + math.sqrt(radicand) if radicand > 0.0 else -half
    return root if root < v_max_mps else v_max_mps


def mask_row(
    occupied: bool,
    speed_mps: float,
    front_gap_m: float,
    dt_s: float,
    v_max_mps: float,
    min_gap_m: float,
    stop_margin_m: float | None = None,
    speed_bound_mps: float | None = None,
) -> list[int]:
    """Availability of the 7 actions of one agent as a plain list (1: available); the rule is
    the module's. ``speed_bound_mps`` is rule 6's bound on the speed after the step
    (:func:`junction_speed_bound`; ``None``: ``v_max``, no junction limit binds). Plain Python on
    purpose: for one vehicle it is several times faster than numpy's small-array overhead, and it
    runs for every slot on every step."""
    if not occupied:
        return NOOP_ONLY_MASK
    if speed_mps != speed_mps or front_gap_m != front_gap_m:  # NaN
        raise ValueError(f"mask inputs must not be NaN (speed={speed_mps}, gap={front_gap_m})")
    bounded = False
    high = v_max_mps + _SPEED_TOLERANCE
    if speed_bound_mps is not None:
        if speed_bound_mps != speed_bound_mps:  # NaN
            raise ValueError(f"mask inputs must not be NaN (speed bound={speed_bound_mps})")
        if speed_bound_mps < v_max_mps:
            bounded = True
            high = speed_bound_mps + _SPEED_TOLERANCE
    low = -_SPEED_TOLERANCE
    shielded = stop_margin_m is not None
    too_close = front_gap_m < min_gap_m
    row = []
    for i, accel in enumerate(ACCELERATIONS_MPS2):
        after = speed_mps + accel * dt_s
        if accel < 0.0:
            ok = low <= after or (shielded and speed_mps > 0.0)
            # Rule 6 on decelerations: the speed they end at (0 when clamped) must keep the bound
            # too; full braking stays.
            if ok and bounded and i != _FULL_BRAKE and (after if after > 0.0 else 0.0) > high:
                ok = False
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
    """:func:`mask_row` of occupied slots under one spec, memoised on ``(speed, gap, bound)``.

    Why: the mask is a pure function of the speed, the sensed gap and rule 6's speed bound once
    the spec is fixed, and the same triples come back step after step (vehicles at rest or at the
    speed limit with nothing ahead; the bound is ``None`` or ``v_max`` away from a junction
    limit), so a dict lookup replaces most of the rule's work. The stored rows are the very lists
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
        self._rows: dict[tuple[float, float, float | None], list[int]] = {}
        self._max_size = max_size

    def row(
        self, speed_mps: float, front_gap_m: float, speed_bound_mps: float | None = None
    ) -> list[int]:
        """``mask_row(True, speed_mps, front_gap_m, *spec values, speed_bound_mps)``."""
        key = (speed_mps, front_gap_m, speed_bound_mps)
        found = self._rows.get(key)
        if found is None:
            found = mask_row(True, speed_mps, front_gap_m, *self._args, speed_bound_mps)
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
    speed_bounds_mps: Sequence[float | None] | None = None,
) -> np.ndarray:
    """Availability of the 7 actions for a batch of agents.

    Args:
        occupied: length ``n``, whether each slot holds a vehicle.
        speeds_mps: length ``n``, current speeds (ignored for empty slots).
        front_gaps_m: length ``n``, head-to-tail distance to the obstacle ahead (``inf``: none).
        stop_margin_m: the stopping rule's margin (rule 5); ``None`` turns rules 5 and the
            clamped decelerations of rule 2 off (the paper's mask alone).
        speed_bounds_mps: length ``n``, rule 6's bound of each agent
            (:func:`junction_speed_bound`; ``None``: no junction limit, for one or all agents).

    Returns:
        shape ``(n, N_ACTIONS)``, int8, 1 where the action is available.

    One :func:`mask_row` per agent.
    """
    bounds = [None] * len(speeds_mps) if speed_bounds_mps is None else speed_bounds_mps
    rows = [
        mask_row(present, speed, gap, dt_s, v_max_mps, min_gap_m, stop_margin_m, bound)
        for present, speed, gap, bound in zip(
            occupied, speeds_mps, front_gaps_m, bounds, strict=True
        )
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
    speed_bound_mps: float | None = None,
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
        [speed_bound_mps],
    )[0]


def checked_actions(
    actions: Sequence[object], rows: Sequence[Sequence[int]], skip: Collection[int] = ()
) -> list[int]:
    """``actions`` (one per agent) as action indices, each checked against its agent's mask row
    in ``rows``; agents in ``skip`` get the no-op (the caller drives them otherwise).

    Raises ``ValueError`` naming the agent for a wrong number of actions, an action that is not
    an integer index, an index out of range or an action its mask does not allow: the caller
    lets nothing reach the simulator then."""
    if len(actions) != len(rows):
        raise ValueError(f"expected {len(rows)} actions, got {len(actions)}")
    n_actions = len(ACCELERATIONS_MPS2)
    chosen = []
    for agent, action in enumerate(actions):
        if agent in skip:
            chosen.append(NOOP_ACTION)
            continue
        if type(action) is int and 0 <= action < n_actions and rows[agent][action]:
            chosen.append(action)  # the common case, decided as below
            continue
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
            raise ValueError(f"agent {agent}: action {action!r} is not an integer index")
        index = int(action)
        if not 0 <= index < n_actions:
            raise ValueError(f"agent {agent}: action {index} is out of range [0, {n_actions})")
        if not rows[agent][index]:
            available = [i for i, ok in enumerate(rows[agent]) if ok]
            raise ValueError(
                f"agent {agent}: action {index} ({ACCELERATIONS_MPS2[index]:+} m/s^2) is not "
                f"available; available: {available}"
            )
        chosen.append(index)
    return chosen


def paper_masks(
    spec: CavSpec, speeds_mps: Sequence[float | None], front_gaps_m: Sequence[float]
) -> np.ndarray:
    """The paper's masks of the slots, ``(n_slots, N_ACTIONS)`` int8: rules 1-4 on the leader's
    gap alone (as the range sensor reads it), without a road side's stop lines and stopping
    rule. ``speeds_mps`` per slot, ``None`` for an empty slot (no-op only)."""
    masks = np.zeros((len(speeds_mps), len(ACCELERATIONS_MPS2)), dtype=np.int8)
    for slot, speed in enumerate(speeds_mps):
        masks[slot] = (
            mask_row(True, speed, sensed_gap(front_gaps_m[slot]), spec.step_length_s,
                     spec.v_max_mps, spec.mask_min_gap_m, None)
            if speed is not None else NOOP_ONLY_MASK
        )
    return masks
