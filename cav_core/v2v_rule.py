"""``v2v-fcfs``: the zone rule run by every CAV on what it hears, with no road side.

Why: the zone road side (:mod:`cav_core.zones`) is a central decision, but a pure function of
what every CAV can know: the slot vehicles' positions along their paths and their speeds, the
junction map, and the rule's own history (the order of the last step, how long each vehicle has
been held). So each CAV can run the same rule itself on the ``v2v`` observation
(:mod:`cav_core.v2v`), where every CAV holds the very same numbers of every slot vehicle (its
own included: ``own_to_line``), and take its own part of the decision: a replicated state
machine, decentralised in where it runs, identical in what it decides, as long as every CAV
hears every state (a node that joins late starts with an empty history).

What it cannot see, it guards against:

- a slot's previous vehicle that has left the slot at its exit edge but whose rear may still be
  in a zone: it stays a ``released`` participant, its front extrapolated at its last speed (it
  only speeds up after leaving, so the guess lags it: the safe side), until it has cleared every
  zone;
- the humans behind a slot vehicle are not in the decision: they become slot vehicles (and
  participants) when the vehicle ahead leaves.

A CAV's action is the strongest its mask allows among those that keep it able to stop short of
its obstacle (the decision's ``obstacle_m``) by the mask's stopping margin: the stopping rule of
:func:`cav_core.masks.mask_row` (rule 5), evaluated here instead of by a road side.

Pure Python and NumPy: no ROS, SUMO or torch.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cav_core.junction_map import JunctionMap
from cav_core.masks import MAX_BRAKE_MPS2, mask_row
from cav_core.spec import CavSpec
from cav_core.zones import (
    MAX_HOLD_S,
    POLICY,
    RELEASED,
    Participant,
    ZoneDecision,
    cleared_all,
    decide,
)
from msgs_schema.actions import ACCELERATIONS_MPS2
from msgs_schema.observation import V2V_PEER_FIELDS

REPLACED_BACK_M = 1.0
"""A slot's vehicle is a new one when its front is this much behind the last step's."""
YIELD_SPARE_M = 0.05
"""How far short of its zone a vehicle that yields to an unstoppable newcomer must be able to
stop, braking fully from this step (m)."""
STOP_MARGIN_M = 1.0
"""The stopping rule's margin when the spec carries none (no road side): the zone road side's
default (:attr:`sim_bridge.config.EnvConfig.stop_margin_m`)."""


@dataclass(frozen=True)
class SlotReading:
    """A slot vehicle as the ``v2v`` observation gives it: arc coordinate and speed."""

    u_m: float
    speed_mps: float


@functools.cache
def _field_index(fields: tuple[str, ...]) -> dict[str, int]:
    """Each field's position in a layout (read once per layout: every CAV reads every step)."""
    return {name: i for i, name in enumerate(fields)}


def read_v2v(obs: Sequence[float] | np.ndarray, slot: int,
             spec: CavSpec) -> list[SlotReading | None]:
    """Every slot's vehicle from one CAV's ``v2v`` observation (``None``: empty slot); its own
    from ``own_to_line`` and ``speed``, the peers from their ``to_line`` and ``speed``."""
    index = _field_index(spec.obs_fields)
    scale, speed_scale = spec.normalisation.position_scale_m, spec.normalisation.speed_scale_mps
    n = spec.n_slots
    out: list[SlotReading | None] = [None] * n
    if obs[index["occupied"]] >= 0.5:  # an empty slot's observation still holds its peers
        out[slot] = SlotReading(-float(obs[index["own_to_line"]]) * scale,
                                float(obs[index["speed"]]) * speed_scale)
    width, first = len(V2V_PEER_FIELDS), index["v2v_1_present"]
    for k in range(1, n):
        base = first + (k - 1) * width
        if obs[base] >= 0.5:
            out[(slot + k) % n] = SlotReading(-float(obs[base + 1]) * scale,
                                              float(obs[base + 2]) * speed_scale)
    return out


class V2vZoneRule:
    """One CAV's copy of the replicated zone rule (module docstring)."""

    def __init__(self, spec: CavSpec, margin_m: float | None = None) -> None:
        """``margin_m``: the stopping rule's margin (default: the spec's, or
        :data:`STOP_MARGIN_M` without a road side); a larger one is a more cautious rule
        (``experiments/rule_margin.py`` measures what it buys)."""
        if spec.junction_map is None:
            raise ValueError("the v2v-fcfs rule needs a spec that carries the junction map")
        if margin_m is not None and not (math.isfinite(margin_m) and margin_m >= 0.0):
            raise ValueError(f"margin_m={margin_m} must be a finite number >= 0")
        self.spec = spec
        self.map: JunctionMap = spec.junction_map
        self.margin_m = (margin_m if margin_m is not None else
                         spec.stop_margin_m if spec.stop_margin_m is not None else STOP_MARGIN_M)
        self.reset()

    def reset(self) -> None:
        n = self.map.n_slots
        self.counts = [0] * n
        """Vehicles seen per slot so far (a vehicle's id is ``slot/count``)."""
        self.last: list[SlotReading | None] = [None] * n
        self.ghosts: dict[str, tuple[int, float, float]] = {}
        """Vehicles that left their slot and may not have cleared their zones: id -> (slot,
        extrapolated front, last speed)."""
        self.order: tuple[str, ...] = ()
        self.held_steps: dict[str, int] = {}
        self.decision: ZoneDecision | None = None

    def vehicle_id(self, slot: int) -> str:
        return f"{slot}/{self.counts[slot]}"

    def observe(self, readings: Sequence[SlotReading | None]) -> ZoneDecision:
        """One step of the rule on every slot's vehicle (the same on every CAV)."""
        dt = self.spec.step_length_s
        table = self.map.table
        for vid, (slot, front, speed) in list(self.ghosts.items()):
            front += speed * dt
            if cleared_all(table, slot, front):
                del self.ghosts[vid]
            else:
                self.ghosts[vid] = (slot, front, speed)
        for slot, now in enumerate(readings):
            before = self.last[slot]
            replaced = now is None or before is None or now.u_m < before.u_m - REPLACED_BACK_M
            if before is not None and replaced:
                # the slot's vehicle is gone: guard its zones until it has cleared them
                front = before.u_m + before.speed_mps * dt
                if not cleared_all(table, slot, front):
                    self.ghosts[self.vehicle_id(slot)] = (slot, front, before.speed_mps)
            if now is not None and replaced:
                self.counts[slot] += 1
            self.last[slot] = now
        participants = [Participant(self.vehicle_id(slot), slot, r.u_m, r.speed_mps, POLICY)
                        for slot, r in enumerate(readings) if r is not None]
        participants += [Participant(vid, slot, front, speed, RELEASED)
                         for vid, (slot, front, speed) in self.ghosts.items()]
        overdue = [vid for vid, steps in self.held_steps.items() if steps * dt >= MAX_HOLD_S]
        order = self._unstoppable_first(participants)
        decision = decide(participants, table, order, overdue=overdue,
                          v_max_mps=self.spec.v_max_mps)
        self.held_steps = {p.vid: self.held_steps.get(p.vid, 0) + 1 for p in participants
                           if p.vid in decision.held}
        self.order = decision.order
        self.decision = decision
        return decision

    def _unstoppable_first(self, participants: Sequence[Participant]) -> tuple[str, ...]:
        """The previous order, with every vehicle new to it that cannot stop before its zone
        with an earlier vehicle placed before that one where the earlier one can still stop
        before its own zone of the pair (a human who became a slot vehicle at speed right behind
        the one that left: no road side capped its speed). The zone rule would put it last and
        hold it at a zone it cannot stop for; the other can yield."""
        order = list(self.order)
        if not order:
            return ()
        place = {vid: k for k, vid in enumerate(order)}
        table = self.map.table
        zones, length = table.zones, table.vehicle_length_m
        dt, b = self.spec.step_length_s, MAX_BRAKE_MPS2
        margin = self.margin_m
        known = [p for p in participants if p.vid in place]
        for p in participants:
            if p.vid in place or p.driver != POLICY:
                continue
            reach = p.front_m + p.speed_mps * dt + p.speed_mps ** 2 / (2.0 * b) + margin
            before = None
            for q in known:
                mine, theirs = zones[p.slot][q.slot], zones[q.slot][p.slot]
                if mine is None or theirs is None or q.front_m - length > theirs[1]:
                    continue
                if reach <= mine[0]:
                    continue  # p can stop before the zone: the rule's order stands
                # q brakes fully from this step on: it must stop short of its zone (no margin:
                # the alternative is a collision)
                q_reach = q.front_m + q.speed_mps ** 2 / (2.0 * b) + YIELD_SPARE_M
                if q.driver == POLICY and q_reach <= theirs[0]:
                    k = place[q.vid]
                    before = k if before is None else min(before, k)
            if before is not None:
                order.insert(before, p.vid)
                place = {vid: k for k, vid in enumerate(order)}
        return tuple(order)

    def action(self, slot: int, reading: SlotReading, mask: Sequence[int],
               leader_m: float = math.inf) -> int:
        """The strongest action of ``mask`` that keeps ``slot``'s vehicle able to stop short of
        its obstacle, the nearer of its zone obstacle and its leader ``leader_m`` ahead (the
        weakest action of the mask if none does)."""
        assert self.decision is not None
        spec = self.spec
        gap = min(self.decision.obstacle_m.get(self.vehicle_id(slot), math.inf), leader_m)
        safe = mask_row(True, reading.speed_mps, gap, spec.step_length_s, spec.v_max_mps,
                        0.0, self.margin_m)
        allowed = [i for i, ok in enumerate(mask) if ok and safe[i]]
        if not allowed:
            allowed = [i for i, ok in enumerate(mask) if ok]
            return min(allowed, key=lambda i: ACCELERATIONS_MPS2[i])
        return max(allowed, key=lambda i: ACCELERATIONS_MPS2[i])
