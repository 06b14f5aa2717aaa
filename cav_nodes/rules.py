"""Hand-written rules that read the ``v2x`` observation: what the action space allows beyond
``accelerate`` without any learning (the bar a learned coordination policy has to clear).

Under the zone road side (:mod:`cav_core.zones`) a CAV that may not enter yet has an obstacle at
its hold point (or at the first zone a moving holder still occupies), and the road side tells it
roughly how long that zone stays held (``v2i_zone_wait``). ``accelerate`` ignores that: it drives
at full acceleration until the mask's stopping rule brakes it hard, stops at the line and starts
again from rest once the zone clears. Both rules here use the same mask (so they are exactly as
safe) and choose only among its actions:

- ``glide`` (*arrive as the zone clears*): while the road side holds it, drive at the speed that
  covers the distance to the obstacle in the announced waiting time, ``v* = (gap - margin) /
  wait``, choosing the available action whose next speed is closest to ``v*``; when nothing holds
  it, ``accelerate``. It reaches the zone moving instead of from rest, so it clears the zone
  sooner and its lane's queue follows at speed.
- ``yield`` (*let a conflicting platoon through first*): ``glide``, and in addition, while it is
  still before its stop line and a vehicle of a conflicting movement is already inside the
  junction or granted and nearer its own line, it does not accelerate (the no-op, or the mildest
  deceleration the mask leaves: :func:`cav_core.fallback.fallback_action`): the road side's
  order among vehicles that can still stop goes by stopping slack, so keeping its speed lets the
  other lane's vehicles (and the human queue behind them, which the road side grants as a
  platoon) cross first, instead of reaching the line first and holding them.

The conflicting movements are the layout rule's (:data:`cav_core.shield.CONFLICTS`), read
relative to the agent's slot as the ``v2x`` peers are. Pure functions of the observation and the
mask: the same rule runs in process and in a CAV node.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from cav_core.fallback import fallback_action
from cav_core.kinematics import next_speed
from cav_core.shield import CONFLICTS
from cav_core.spec import CavSpec
from cav_core.v2v_rule import V2vZoneRule, read_v2v
from cav_core.zones import MAX_WAIT_S
from msgs_schema.actions import ACCELERATIONS_MPS2, NOOP_ACTION
from msgs_schema.observation import V2X_PEER_FIELDS

GLIDE_MARGIN_M = 2.0
"""How far short of its obstacle a gliding CAV aims to be when the announced wait ends (m)."""


def strongest_action(mask: np.ndarray) -> int:
    """The available action with the highest acceleration: the ``accelerate`` rule."""
    return int(max(np.flatnonzero(mask), key=lambda i: ACCELERATIONS_MPS2[i]))


def action_towards(speed_mps: float, target_mps: float, mask: np.ndarray, spec: CavSpec) -> int:
    """The available action whose next speed is closest to ``target_mps`` (ties: the stronger
    acceleration), with the kinematics the environment applies."""
    def key(i: int) -> tuple[float, float]:
        after = next_speed(speed_mps, ACCELERATIONS_MPS2[i], spec.step_length_s, spec.v_max_mps)
        return abs(after - target_mps), -ACCELERATIONS_MPS2[i]

    return min((int(i) for i in np.flatnonzero(mask)), key=key)


class _V2xReader:
    """Indices and scales of the ``v2x`` entries a rule reads."""

    def __init__(self, spec: CavSpec) -> None:
        if spec.obs_mode != "v2x":
            raise ValueError(f"these rules read the v2x observation, not {spec.obs_mode!r}")
        index = {name: i for i, name in enumerate(spec.obs_fields)}
        self.speed = index["speed"]
        self.gap = index["obstacle_gap"]
        self.inside = index["in_junction"]
        self.granted = index["v2i_granted"]
        self.wait = index["v2i_zone_wait"]
        self.to_entry = index["dist_to_entry"]
        self.peer0 = index["v2v_1_present"]
        self.peer_width = len(V2X_PEER_FIELDS)
        self.scale_m = spec.normalisation.position_scale_m
        self.scale_mps = spec.normalisation.speed_scale_mps


def glide_action(obs: np.ndarray, mask: np.ndarray, spec: CavSpec, reader: _V2xReader) -> int:
    """The ``glide`` rule's action (module docstring)."""
    if obs[reader.granted] >= 0.5 or obs[reader.wait] <= 0.0 or obs[reader.gap] >= 1.0:
        return strongest_action(mask)
    gap_m = float(obs[reader.gap]) * reader.scale_m
    wait_s = float(obs[reader.wait]) * MAX_WAIT_S
    target = max(gap_m - GLIDE_MARGIN_M, 0.0) / wait_s
    return action_towards(float(obs[reader.speed]) * reader.scale_mps, target, mask, spec)


def conflicting_platoon_first(obs: np.ndarray, slot: int, reader: _V2xReader) -> bool:
    """Whether a vehicle of a conflicting movement is inside the junction, or granted and nearer
    its stop line than this CAV is to its own."""
    own_to_line = float(obs[reader.to_entry])
    n = len(CONFLICTS)
    for k in range(1, n):
        if (slot + k) % n not in CONFLICTS[slot]:
            continue
        base = reader.peer0 + (k - 1) * reader.peer_width
        present, to_line, _speed, granted, inside = obs[base:base + reader.peer_width]
        if present < 0.5:
            continue
        if inside >= 0.5 or (granted >= 0.5 and 0.0 <= to_line < own_to_line):
            return True
    return False


class RulePolicy:
    """A rule of this module for one slot (the :class:`cav_nodes.policies.AgentPolicy`
    protocol); it needs the ``v2x`` observation, which ``scenario_overrides`` asks for."""

    name = "rule"
    cav_driver = "policy"
    scenario_overrides: ClassVar[dict[str, object]] = {"obs": "v2x"}

    def __init__(self, slot: int = 0, spec: CavSpec | None = None) -> None:
        if spec is None:
            raise ValueError(f"the {self.name} rule needs the scenario's spec (v2x observation)")
        self.slot = slot
        self.spec = spec
        self._reader = _V2xReader(spec)

    def reset(self, episode_seed: int) -> None:
        del episode_seed

    def act(self, obs: np.ndarray, mask: np.ndarray, vehicle_id: str | None) -> int:
        if vehicle_id is None:
            return NOOP_ACTION
        return self.choose(np.asarray(obs, dtype=np.float64), np.asarray(mask))

    def choose(self, obs: np.ndarray, mask: np.ndarray) -> int:
        raise NotImplementedError

    def preferred(self, mask: np.ndarray) -> int | None:
        """A rule of the observation has no preference under another mask: ``None``."""
        del mask
        return None


class GlidePolicy(RulePolicy):
    """``glide``: arrive as the zone clears (module docstring)."""

    name = "glide"

    def choose(self, obs: np.ndarray, mask: np.ndarray) -> int:
        return glide_action(obs, mask, self.spec, self._reader)


class YieldPolicy(RulePolicy):
    """``yield``: ``glide``, and let a conflicting platoon through first (module docstring)."""

    name = "yield"

    def choose(self, obs: np.ndarray, mask: np.ndarray) -> int:
        reader = self._reader
        glide = glide_action(obs, mask, self.spec, reader)
        before_line = obs[reader.inside] < 0.5 and obs[reader.to_entry] > 0.0
        if before_line and conflicting_platoon_first(obs, self.slot, reader):
            return min(glide, fallback_action(mask), key=lambda i: ACCELERATIONS_MPS2[i])
        return glide


class V2vFcfsPolicy(RulePolicy):
    """``v2v-fcfs``: every CAV runs the zone rule on what it hears (:mod:`cav_core.v2v_rule`),
    on the ``v2v`` observation, with or without a road side. It reads every step, its slot
    empty or not, so that its copy of the rule's history stays the same as every other CAV's."""

    name = "v2v-fcfs"
    scenario_overrides: ClassVar[dict[str, object]] = {"obs": "v2v"}

    def __init__(self, slot: int = 0, spec: CavSpec | None = None,
                 margin_m: float | None = None) -> None:
        if spec is None or spec.obs_mode != "v2v":
            raise ValueError(f"the {self.name} rule reads the v2v observation: it needs the "
                             "scenario's spec with obs=v2v")
        self.slot = slot
        self.spec = spec
        self.rule = V2vZoneRule(spec, margin_m)
        self._gap = spec.obs_fields.index("obstacle_gap")

    def reset(self, episode_seed: int) -> None:
        del episode_seed
        self.rule.reset()

    def act(self, obs: np.ndarray, mask: np.ndarray, vehicle_id: str | None) -> int:
        readings = read_v2v(obs, self.slot, self.spec)
        self.rule.observe(readings)
        own = readings[self.slot]
        if vehicle_id is None or own is None:
            return NOOP_ACTION
        leader_m = float(obs[self._gap]) * self.spec.normalisation.position_scale_m
        return self.rule.action(self.slot, own, [int(m) for m in mask], leader_m)

    def choose(self, obs: np.ndarray, mask: np.ndarray) -> int:  # act() decides
        raise NotImplementedError


RULES: dict[str, type[RulePolicy]] = {"glide": GlidePolicy, "yield": YieldPolicy,
                                      "v2v-fcfs": V2vFcfsPolicy}
"""The rules of this module by name."""
