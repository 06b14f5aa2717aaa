"""The one spec of what a CAV must know about its scenario, and how it travels with the data.

A :class:`CavSpec` is everything that turns a vehicle's own reading into its observation and its
action mask: step length, top speed, the mask's minimum gap and stopping margin (``None`` when the
safety shield is off), where the junction begins, the observation's normalisation and layout
(with its version), the slot count, the range sensor's look-ahead and each slot's speed limit
through the junction (rule 6 of :mod:`cav_core.masks`). The environment builds it
from its configuration (:meth:`sim_bridge.env.IntersectionEnv.spec`); the bridge publishes it once
per run on a latched topic; the recorder writes it into every bag; the CAV nodes check it against
theirs; checkpoints carry it in their metadata; the bag reader decodes with the spec it finds.

The JSON form (:meth:`CavSpec.to_json` / :meth:`CavSpec.from_json`) is strict: a missing or
unknown field is an error naming it, so a spec written by another version of the code is never
half-read.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from typing import Any

from cav_core.junction_map import JunctionMap
from msgs_schema.actions import ACCELERATIONS_MPS2
from msgs_schema.observation import (
    OBS_FIELDS,
    OBS_LAYOUTS,
    OBS_VERSION,
    ObservationNormalisation,
    obs_mode_of,
)
from msgs_schema.topics import N_SLOTS


def legacy_road_side(safety_shield: object = True, conflict_model: object = "zones") -> str:
    """The ``road_side`` that the settings it replaced meant: ``safety_shield=false`` is
    ``none``; otherwise ``conflict_model`` names the rule (``zones`` unless given)."""
    return str(conflict_model) if safety_shield else "none"


class SpecError(ValueError):
    """A spec that cannot be read, or two specs that do not agree; the message names the fields."""


def _load_json(text: str, source: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise SpecError(f"{source}: not JSON ({exc})") from None


@dataclass(frozen=True)
class CavSpec:
    """What a CAV needs to know about its scenario (see the module docstring)."""

    junction_entry_m: float
    """Distance from the junction centre to the end of every approach lane, along its arm (m)."""
    step_length_s: float = 0.1
    """Decision and simulation step (s)."""
    v_max_mps: float = 15.0
    """Top speed the mask keeps every CAV under (the speed limit, m/s)."""
    mask_min_gap_m: float = 5.0
    """Closer than this to the obstacle ahead, only decelerations are available (m)."""
    stop_margin_m: float | None = 1.0
    """The stopping rule's margin (m); ``None``: the safety shield is off (the paper's mask)."""
    position_scale_m: float = 100.0
    """Divisor of positions and distances in the observation (the arm length, m)."""
    speed_scale_mps: float = 15.0
    """Divisor of the speed in the observation (m/s)."""
    lookahead_m: float = 100.0
    """Range of the forward range reading; farther obstacles read as ``inf`` (m)."""
    n_slots: int = N_SLOTS
    """Agent slots of the junction (one per incoming lane)."""
    obs_fields: tuple[str, ...] = OBS_FIELDS
    """Observation layout, entry by entry (:mod:`msgs_schema.observation`)."""
    obs_version: int = OBS_VERSION
    """Version of the observation's meaning; bumped whenever an entry changes meaning."""
    accelerations_mps2: tuple[float, ...] = ACCELERATIONS_MPS2
    """The action table (:mod:`msgs_schema.actions`)."""
    road_side: str = ""
    """The road side the CAVs run under (``sim_bridge.config.ROAD_SIDES``; ``none``: the paper's
    setting). The network never reads it; it tells a bag's or a checkpoint's reader what the
    vehicles' decisions were made under. Left empty (a hand-built spec), or in a spec written
    before the field existed, it reads as ``none`` without the stopping rule and ``zones`` with
    it."""
    junction_speed_mps: tuple[float, ...] = ()
    """Per slot, the speed limit through the junction: the lowest speed of the slot's internal
    lanes in the network (m/s; the mask's rule 6 caps the speed at it near and inside the
    junction). ``()``: no junction limits (hand-built specs); otherwise one value per slot."""
    junction_map: JunctionMap | None = None
    """The junction's map (every slot's path and the conflict zones) that the ``v2v``
    observation reads (:mod:`cav_core.v2v`); ``None`` for the other modes, and in a spec written
    before the field existed."""

    def __post_init__(self) -> None:
        for name in ("junction_entry_m", "step_length_s", "v_max_mps", "mask_min_gap_m",
                     "position_scale_m", "speed_scale_mps", "lookahead_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                math.isfinite(value) and value > 0
            ):
                raise SpecError(f"spec field {name}={value!r} must be a finite number > 0")
        if self.stop_margin_m is not None and (
            isinstance(self.stop_margin_m, bool)
            or not isinstance(self.stop_margin_m, (int, float))
            or not math.isfinite(self.stop_margin_m)
            or self.stop_margin_m <= 0
        ):
            raise SpecError(
                f"spec field stop_margin_m={self.stop_margin_m!r} must be a number > 0 or null"
            )
        if self.road_side == "":
            object.__setattr__(self, "road_side", "none" if self.stop_margin_m is None else "zones")
        if not isinstance(self.road_side, str):
            raise SpecError(f"spec field road_side={self.road_side!r} must be a road side's name")
        if isinstance(self.n_slots, bool) or not isinstance(self.n_slots, int) or self.n_slots < 1:
            raise SpecError(f"spec field n_slots={self.n_slots!r} must be an int >= 1")
        limits = self.junction_speed_mps
        if not isinstance(limits, tuple) or (limits and (len(limits) != self.n_slots or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
            or v <= 0 for v in limits
        ))):
            raise SpecError(
                f"spec field junction_speed_mps={limits!r} must be empty or "
                f"{self.n_slots} (n_slots) finite numbers > 0"
            )
        try:
            obs_mode_of(self.obs_fields, self.obs_version)
        except ValueError as exc:
            raise SpecError(f"spec fields obs_fields/obs_version: {exc}") from None
        if self.junction_map is not None and (
                not isinstance(self.junction_map, JunctionMap)
                or self.junction_map.n_slots != self.n_slots):
            raise SpecError(f"spec field junction_map must be a map of {self.n_slots} slots")
        if self.obs_mode == "v2v" and self.junction_map is None:
            raise SpecError("spec field junction_map: the v2v observation needs the map")

    @classmethod
    def layout_fields(cls, obs_mode: str) -> dict[str, Any]:
        """``obs_fields`` and ``obs_version`` of an observation mode (``paper`` or ``v2x``), as
        keyword arguments of the constructor."""
        if obs_mode not in OBS_LAYOUTS:
            raise SpecError(f"unknown observation mode {obs_mode!r}: expected one of "
                            f"{sorted(OBS_LAYOUTS)}")
        fields, version = OBS_LAYOUTS[obs_mode]
        return {"obs_fields": fields, "obs_version": version}

    @property
    def obs_mode(self) -> str:
        """``paper`` (the 10 entries of the paper's observation) or ``v2x`` (plus what connected
        vehicles and the road side would tell the CAV; :mod:`msgs_schema.observation`)."""
        return obs_mode_of(self.obs_fields, self.obs_version)

    @property
    def shielded(self) -> bool:
        """Whether the mask's stopping rule (the safety shield) is on."""
        return self.stop_margin_m is not None

    @functools.cached_property
    def normalisation(self) -> ObservationNormalisation:
        return ObservationNormalisation(self.position_scale_m, self.speed_scale_mps)

    def junction_speed_of(self, slot: int) -> float:
        """The junction speed limit of ``slot`` (m/s; ``inf`` when the spec carries none): rule 6
        of :mod:`cav_core.masks` binds only where it is below ``v_max_mps``."""
        return self.junction_speed_mps[slot] if self.junction_speed_mps else math.inf

    @property
    def obs_dim(self) -> int:
        return len(self.obs_fields)

    @property
    def n_actions(self) -> int:
        return len(self.accelerations_mps2)

    # ------------------------------------------------------------------ JSON
    def as_dict(self) -> dict[str, Any]:
        """Plain-dict form (tuples as lists), for JSON."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values["junction_map"] = (self.junction_map.as_dict() if self.junction_map is not None
                                  else None)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), sort_keys=True, allow_nan=False)

    @classmethod
    def from_dict(cls, values: Any, source: str = "spec") -> CavSpec:
        """The spec of a plain dict; :class:`SpecError` naming ``source`` and the field."""
        if not isinstance(values, dict):
            raise SpecError(f"{source}: a spec must be a JSON object, got {type(values).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        if "road_side" not in values:  # written before the field: derived from the margin
            values = {**values, "road_side": ""}
        if "junction_map" not in values:  # written before the field: no map
            values = {**values, "junction_map": None}
        unknown = sorted(set(values) - set(names))
        missing = sorted(set(names) - set(values))
        if unknown or missing:
            raise SpecError(f"{source}: unknown spec field(s) {unknown}, missing {missing}")
        kwargs = dict(values)
        for name in ("obs_fields", "accelerations_mps2", "junction_speed_mps"):
            if not isinstance(kwargs[name], (list, tuple)):
                raise SpecError(f"{source}: spec field {name} must be a list")
            kwargs[name] = tuple(kwargs[name])
        if kwargs["junction_map"] is not None:
            try:
                kwargs["junction_map"] = JunctionMap.from_dict(kwargs["junction_map"])
            except ValueError as exc:
                raise SpecError(f"{source}: spec field {exc}") from None
        try:
            return cls(**kwargs)
        except SpecError as exc:
            raise SpecError(f"{source}: {exc}") from None

    @classmethod
    def from_json(cls, text: str, source: str = "spec") -> CavSpec:
        return cls.from_dict(_load_json(text, source), source)

    # ------------------------------------------------------------------ comparison
    def differences(self, other: CavSpec, ignore: tuple[str, ...] = ()) -> list[str]:
        """``field: mine != theirs`` for every field that differs (empty: the same spec), but
        those named in ``ignore``."""
        return [
            f"{f.name}: {getattr(self, f.name)!r} != {getattr(other, f.name)!r}"
            for f in dataclasses.fields(self)
            if f.name not in ignore and getattr(self, f.name) != getattr(other, f.name)
        ]

    def require_equal(self, other: CavSpec, mine: str, theirs: str) -> None:
        """Raise :class:`SpecError` naming every differing field (``mine`` vs ``theirs``)."""
        diff = self.differences(other)
        if diff:
            raise SpecError(
                f"{mine} and {theirs} disagree on {', '.join(d.split(':')[0] for d in diff)} "
                f"({mine} != {theirs}: {'; '.join(diff)})"
            )


@dataclass(frozen=True)
class RunDescription:
    """What the bridge says about its run on the latched spec topic, and what a bag records.

    ``run_id`` tells one run from another on the same ROS domain (a second stack there is a fault
    every process stops on); ``config`` is the environment's whole configuration (nested plain
    dict, as :meth:`sim_bridge.config.EnvConfig.as_dict` gives it), for provenance and for checking
    ``--set`` values against a recording.
    """

    run_id: str
    spec: CavSpec
    config: dict[str, Any] = dataclasses.field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(
            {"run_id": self.run_id, "spec": self.spec.as_dict(), "config": self.config},
            sort_keys=True,
            allow_nan=False,
        )

    @classmethod
    def from_json(cls, text: str, source: str = "run description") -> RunDescription:
        values = _load_json(text, source)
        if not isinstance(values, dict) or not isinstance(values.get("run_id"), str):
            raise SpecError(f"{source}: expected an object with a string run_id")
        config = values.get("config", {})
        if not isinstance(config, dict):
            raise SpecError(f"{source}: config must be an object")
        spec = values.get("spec")
        if isinstance(spec, dict) and "road_side" not in spec and "safety_shield" in config:
            # Recorded before the spec carried it: the run's own settings name the rule.
            spec = {**spec, "road_side": legacy_road_side(
                config["safety_shield"], config.get("conflict_model", "zones"))}
        return cls(values["run_id"], CavSpec.from_dict(spec, source), config)

    @staticmethod
    def run_id_of(text: str) -> str:
        """The run id of a description as the spec topic carries it (``<unreadable>`` if it is
        not one): what every process compares with its own to spot a second stack."""
        try:
            return RunDescription.from_json(text).run_id
        except SpecError:
            return "<unreadable>"

    def flat_config(self) -> dict[str, Any]:
        """The configuration with the scenario's fields lifted to the top level (the names
        ``--set`` takes)."""
        flat = {k: v for k, v in self.config.items() if k != "scenario"}
        flat.update(self.config.get("scenario", {}))
        return flat
