"""Typed, validated configuration of the scenario and the environment.

Defaults are the paper's tables (simulation, RL environment, IDM). Every field is checked in
``__post_init__`` and a wrong value raises ``ValueError`` naming the field; ``from_kwargs`` rejects
unknown names the same way, so nothing a user types is silently ignored or clamped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_core.rewards import REWARDS
from cav_core.spec import legacy_road_side
from msgs_schema.observation import OBS_LAYOUTS
from msgs_schema.topics import N_SLOTS

JUNCTION_TYPES = ("priority", "right_before_left", "allway_stop", "traffic_light", "overpass")
"""Junction types of the scenario: SUMO's unsignalised ones, an actuated signal and an overpass."""
SUMO_NODE_TYPES = {"overpass": "unregulated"}
"""SUMO node type of a junction type where the names differ (the others are SUMO's own names)."""
SHIELDED_JUNCTION_TYPES = ("priority", "right_before_left", "allway_stop")
"""Unsignalised junction types with SUMO's foe matrix: the road side keeps their conflicting
movements apart. A policy drives at these and at ``overpass`` (no movement conflicts with another
there, so the road side holds nobody: the ``overpass`` limit), never at ``traffic_light``, where a
CAV under speed mode 0 would run a red light (SUMO drives the ``signal`` reference)."""
CAV_DRIVERS = ("policy", "sumo")
ROAD_SIDES = ("zones", "box", "conservative", "none", "free")
"""Values of ``road_side`` (:mod:`sim_bridge.road_side` has one class per rule)."""
WARMUP_DRIVERS = ("policy", "sumo")
INITIAL_SPEEDS = ("rest", "random")
DEPRECATED_NAMES = ("safety_shield", "conflict_model")
"""Settings replaced by ``road_side``; still accepted for one release (a notice says so)."""
OBS_MODES = tuple(OBS_LAYOUTS)


def _require(condition: bool, name: str, value: Any, rule: str) -> None:
    if not condition:
        raise ValueError(f"config value {name}={value!r} is invalid: {rule}")


def _positive(name: str, value: float) -> None:
    _require(
        isinstance(value, (int, float)) and math.isfinite(value) and value > 0,
        name,
        value,
        "must be a finite number > 0",
    )


def _non_negative(name: str, value: float) -> None:
    _require(
        isinstance(value, (int, float)) and math.isfinite(value) and value >= 0,
        name,
        value,
        "must be a finite number >= 0",
    )


_TYPE_RULES: dict[str, tuple[tuple[type, ...], str]] = {
    "float": ((int, float), "a number"),
    "int": ((int,), "an integer"),
    "bool": ((bool,), "true or false"),
    "str": ((str,), "a string"),
}


def _check_types(instance: object) -> None:
    """Every field of a config dataclass has its annotated type (``float``: any real number;
    ``bool`` is no number here, and no string is a number): a ``--set`` value of the wrong type
    is refused naming the field before anything starts."""
    for f in dataclasses.fields(instance):  # type: ignore[arg-type]
        rule = _TYPE_RULES.get(str(f.type))
        if rule is None:
            continue
        value = getattr(instance, f.name)
        allowed, described = rule
        wrong_bool = isinstance(value, bool) and bool not in allowed
        _require(isinstance(value, allowed) and not wrong_bool, f.name, value,
                 f"must be {described}")


@dataclass(frozen=True)
class ScenarioConfig:
    """What the SUMO files describe: geometry, traffic demand and the human drivers' model.

    The scenario files depend on these fields only, so equal configs share one generated folder.
    """

    density_veh_h_lane: float = DEFAULT_DENSITY_VEH_H_LANE
    """Mean demand of every incoming lane, vehicles per hour (Poisson arrivals)."""
    arm_length_m: float = 100.0
    """Length of each incoming and outgoing lane, from the junction edge to the arm's end."""
    lane_width_m: float = 3.2
    """Width of every lane."""
    speed_limit_mps: float = 15.0
    """Speed limit of every lane, also the CAVs' maximum speed."""
    junction_type: str = "priority"
    """Junction type: SUMO's ``priority`` (east-west is the major road), ``right_before_left`` or
    ``allway_stop`` (none of them has a signal); ``traffic_light``: a signal running SUMO's
    actuated programme (the ``signal`` reference, SUMO-driven only); ``overpass``: an unregulated
    SUMO junction without junction collision checks, where crossing vehicles do not interact, as
    if the movements were grade-separated: the ``overpass`` limit (``accelerate`` driving the
    CAVs, no movement in conflict with another) and the SUMO-driven ``overpass-sumo``."""
    vehicle_length_m: float = 5.0
    """Length of every vehicle, CAV or human."""
    idm_desired_speed_mps: float = 15.0
    """IDM desired speed v_d (paper: 15 m/s)."""
    idm_time_gap_s: float = 1.0
    """IDM time gap T (paper: 1.0 s)."""
    idm_min_gap_m: float = 5.0
    """IDM minimum gap s_0 (paper: 5.0 m)."""
    idm_delta: float = 4.0
    """IDM acceleration exponent delta (paper: 4)."""
    idm_accel_mps2: float = 2.6
    """IDM maximum acceleration a (not in the paper; SUMO's default)."""
    idm_decel_mps2: float = 4.5
    """IDM comfortable deceleration b (not in the paper; SUMO's default)."""
    initial_vehicles_per_lane: int = 1
    """Vehicles placed on every incoming lane at time 0, at rest at a random position (drawn by SUMO
    from the episode seed), so that traffic is present from the first step. At rest, because a
    vehicle dropped in at speed close to the junction may be unable to stop for a crossing one:
    no controller could avoid such a crash, and the safety shield assumes none is inherited."""
    demand_duration_s: float = 3600.0
    """How long the flows run; episodes longer than this see the road empty out."""

    def __post_init__(self) -> None:
        _check_types(self)
        for name in (
            "arm_length_m",
            "lane_width_m",
            "speed_limit_mps",
            "vehicle_length_m",
            "idm_desired_speed_mps",
            "idm_time_gap_s",
            "idm_delta",
            "idm_accel_mps2",
            "idm_decel_mps2",
            "demand_duration_s",
        ):
            _positive(name, getattr(self, name))
        _non_negative("density_veh_h_lane", self.density_veh_h_lane)
        _non_negative("idm_min_gap_m", self.idm_min_gap_m)
        _require(
            self.junction_type in JUNCTION_TYPES,
            "junction_type",
            self.junction_type,
            f"must be one of {JUNCTION_TYPES}",
        )
        _require(
            isinstance(self.initial_vehicles_per_lane, int)
            and 0 <= self.initial_vehicles_per_lane <= 3,
            "initial_vehicles_per_lane",
            self.initial_vehicles_per_lane,
            "must be an int in [0, 3]",
        )
        _require(
            self.arm_length_m >= 30.0, "arm_length_m", self.arm_length_m, "must be at least 30 m"
        )

    def digest(self) -> str:
        """Short stable hash of the fields, naming the folder of generated files."""
        payload = json.dumps(dataclasses.asdict(self), sort_keys=True).encode()
        return hashlib.sha256(payload).hexdigest()[:12]


@dataclass(frozen=True)
class EnvConfig:
    """How an episode runs and is scored, on top of a :class:`ScenarioConfig`."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    step_length_s: float = 0.1
    """Simulation and decision step (paper: 0.1 s)."""
    episode_steps: int = 200
    """Steps per episode (paper: 200); reaching it is a truncation, not a termination."""
    warmup_steps: int = 0
    """Steps run before step 0 of an episode, neither scored nor stored (0: the episode starts
    at time 0); who drives them is ``warmup_driver``."""
    n_agents: int = N_SLOTS
    """Number of agent slots; must be 8, one per incoming lane of the 4-arm, 2-lane junction."""
    mask_min_gap_m: float = 5.0
    """Minimum head-to-tail distance of the action mask: closer than this to its leader, a CAV may
    only decelerate. The paper gives no value; we take the IDM minimum gap s_0."""
    stop_margin_m: float = 1.0
    """Margin of the mask's stopping rule: full braking must stop a CAV at least this far short of
    its obstacle (leader's rear, or a held stop line). Used by every road side but ``none``."""
    collision_gap_m: float = 0.2
    """Paper's collision criterion: head-to-tail distance to the leader below this is a collision
    ("safe relative distance at intersection", 0.2 m)."""
    v_min_mps: float = 2.0
    """Speed under which the reward's low-speed penalty applies (paper: 2 m/s)."""
    alpha_low_speed: float = 0.5
    """alpha_1, weight of the low-speed penalty."""
    alpha_speed: float = 1.0
    """alpha_2, weight of the normalised speed."""
    alpha_collision: float = 5.0
    """alpha_3, weight of the collision penalty."""
    reward: str = "paper"
    """Reward (:mod:`cav_core.rewards`): ``paper``, the paper's, over the 8 slot vehicles;
    ``team``, over every vehicle on the road (humans included), for the coordination runs."""
    terminate_on_collision: bool = False
    """End the episode (termination) at the first collision instead of going on."""
    obs: str = "paper"
    """Observation mode: ``paper``, the CAV's own 10 values; ``v2x``, plus the other slots' states
    (V2V, from their odometry) and the road side's junction state (V2I), 49 values
    (:mod:`msgs_schema.observation`)."""
    road_side: str = "zones"
    """The road side that keeps conflicting movements apart (:mod:`sim_bridge.road_side`):
    ``zones`` (default), vehicles of conflicting movements share the junction and only their
    conflict zones (the stretches of their paths where footprints can touch) are reserved, in an
    order of commitment (:mod:`cav_core.zones`); ``box``, the whole junction is held for every
    movement that conflicts with a vehicle inside it (:mod:`cav_core.shield`), with the conflicts
    read from the junction's geometry (:mod:`sim_bridge.conflicts`); ``conservative``, the same
    box rule with every pair from different arms except opposite throughs in conflict
    (:data:`cav_core.shield.CONFLICTS`, an ablation); ``none``, the paper's setting: no road
    side, the paper's masks only; ``free``, the zone road side with an empty conflict table: it
    holds nobody, so conflicting vehicles drive through each other (a bound for diagnostics, not
    a safe road side). With ``cav_driver=sumo`` SUMO's own junction decides, whatever this says."""
    warmup_driver: str = "policy"
    """Who drives the ``warmup_steps`` before step 0: ``policy`` (default), the policy being
    measured under the road side being measured (without one for ``road_side=none``), so the
    episode starts from traffic that the road side itself built; ``sumo``, SUMO's drivers at its
    priority junction (the earlier protocol, which left the road side SUMO's backlog: about 9
    vehicles queued at rest at 300 veh/h/lane). The references that SUMO drives
    (``cav_driver=sumo``) warm up with SUMO's drivers either way. The warm-up's steps are
    simulated but neither scored nor stored."""
    initial_speed: str = "rest"
    """Speed of the vehicles present at time 0 (``initial_vehicles_per_lane``, the first CAV of
    every lane): ``rest`` (default), at rest, so that no vehicle starts unable to stop for a
    crossing one and the road side's guarantees hold from the first step; ``random``, as the
    paper's vehicles "approach the intersection at random speeds": each drawn uniformly from
    ``[v_min_mps, speed_limit_mps]`` (the paper's 2-15 m/s), a function of the episode seed and
    the vehicle (:func:`cav_core.initial.initial_speed`). The vehicles that arrive later enter at
    SUMO's ``departSpeed="random"`` either way. For the paper's setting (``road_side=none``)."""
    cav_driver: str = "policy"
    """``policy``: slot vehicles follow the actions given to ``step``; ``sumo``: SUMO drives them
    like human vehicles and only the no-op is available (the ``sumo``, ``signal`` and
    ``overpass-sumo`` references). A policy drives at every junction type but ``traffic_light``."""

    def __post_init__(self) -> None:
        _require(
            isinstance(self.scenario, ScenarioConfig), "scenario", self.scenario, "ScenarioConfig"
        )
        _check_types(self)
        for name in ("step_length_s", "v_min_mps", "mask_min_gap_m", "stop_margin_m"):
            _positive(name, getattr(self, name))
        for name in ("collision_gap_m", "alpha_low_speed", "alpha_speed", "alpha_collision"):
            _non_negative(name, getattr(self, name))
        _require(
            isinstance(self.episode_steps, int) and self.episode_steps > 0,
            "episode_steps",
            self.episode_steps,
            "must be an int > 0",
        )
        _require(
            isinstance(self.warmup_steps, int) and self.warmup_steps >= 0,
            "warmup_steps",
            self.warmup_steps,
            "must be an int >= 0",
        )
        _require(
            self.n_agents == N_SLOTS, "n_agents", self.n_agents,
            f"must be {N_SLOTS} (one per incoming lane)",
        )
        _require(self.obs in OBS_MODES, "obs", self.obs, f"must be one of {OBS_MODES}")
        _require(self.reward in REWARDS, "reward", self.reward, f"must be one of {REWARDS}")
        _require(
            self.road_side in ROAD_SIDES, "road_side", self.road_side,
            f"must be one of {ROAD_SIDES}",
        )
        _require(
            not (self.obs == "v2x" and self.road_side == "none"), "obs", self.obs,
            "carries the road side's decisions (its V2I entries: rank, grant, hold), and "
            "road_side=none has none to carry: use obs=v2v (peers' broadcasts only), or a road "
            "side",
        )
        _require(
            self.warmup_driver in WARMUP_DRIVERS, "warmup_driver", self.warmup_driver,
            f"must be one of {WARMUP_DRIVERS}",
        )
        _require(
            self.initial_speed in INITIAL_SPEEDS, "initial_speed", self.initial_speed,
            f"must be one of {INITIAL_SPEEDS}",
        )
        _require(
            self.cav_driver in CAV_DRIVERS,
            "cav_driver",
            self.cav_driver,
            f"must be one of {CAV_DRIVERS}",
        )
        policy_junctions = (*SHIELDED_JUNCTION_TYPES, "overpass")
        _require(
            self.cav_driver == "sumo" or self.scenario.junction_type in policy_junctions,
            "junction_type",
            self.scenario.junction_type,
            f"a policy drives the CAVs only at an unsignalised junction "
            f"({', '.join(policy_junctions)}); {self.scenario.junction_type!r} is a "
            f"reference that SUMO drives (cav_driver=sumo)",
        )

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> EnvConfig:
        """Build a config from flat keyword arguments (scenario and env fields mixed).

        ``density`` is accepted as the short name of ``density_veh_h_lane``; the deprecated
        ``safety_shield`` and ``conflict_model`` are mapped to ``road_side`` with a one-line notice
        (:func:`map_deprecated`). Unknown names raise ``ValueError`` listing them.
        """
        if "density" in kwargs:
            kwargs["density_veh_h_lane"] = kwargs.pop("density")
        kwargs = map_deprecated(kwargs)
        scenario_names = {f.name for f in dataclasses.fields(ScenarioConfig)}
        env_names = {f.name for f in dataclasses.fields(cls)} - {"scenario"}
        unknown = sorted(set(kwargs) - scenario_names - env_names)
        if unknown:
            raise ValueError(f"unknown config value(s): {', '.join(unknown)}")
        scenario = ScenarioConfig(**{k: v for k, v in kwargs.items() if k in scenario_names})
        return cls(scenario=scenario, **{k: v for k, v in kwargs.items() if k in env_names})

    @classmethod
    def for_evaluation(cls, density: float, overrides: Mapping[str, Any]) -> EnvConfig:
        """A run's evaluation scenario: its ``density`` and ``overrides`` (``--set``), with
        episodes never cut short at a collision, so that evaluations compare across runs."""
        return cls.from_kwargs(density=density,
                               **{**overrides, "terminate_on_collision": False})

    @classmethod
    def from_recorded(cls, flat: Mapping[str, Any]) -> EnvConfig:
        """The config a bag or a run recorded (flat, as :meth:`RunDescription.flat_config` gives
        it), from this version or an earlier one (:func:`recorded_values`)."""
        return cls.from_kwargs(**recorded_values(flat))

    @property
    def shielded(self) -> bool:
        """Whether a road side keeps the CAVs apart (every ``road_side`` but ``none``): the
        mask's stopping rule is on and the fallback takes an action of the mask."""
        return self.road_side != "none"

    @property
    def mask_stop_margin_m(self) -> float | None:
        """The mask's stopping-rule margin, ``None`` without a road side."""
        return self.stop_margin_m if self.shielded else None

    def as_dict(self) -> dict[str, Any]:
        """Nested plain-dict form, for logs and JSON."""
        return dataclasses.asdict(self)


_noticed: set[str] = set()
"""Deprecation notices already printed by this process (each is printed once)."""


def map_deprecated(values: Mapping[str, Any], notice: bool = True) -> dict[str, Any]:
    """``values`` with the deprecated ``safety_shield`` / ``conflict_model`` replaced by the
    ``road_side`` they meant: ``safety_shield=false`` is ``none``; otherwise ``conflict_model``
    (``zones`` unless given) names the rule. With ``notice``, prints one line to stderr per
    deprecated name (once per process). ``ValueError`` for a bad old value, or for an old name
    given together with ``road_side``."""
    out = dict(values)
    legacy = {name: out.pop(name) for name in DEPRECATED_NAMES if name in out}
    if not legacy:
        return out
    if "road_side" in out:
        raise ValueError(f"config value(s) {', '.join(legacy)} and road_side both given: "
                         f"{', '.join(legacy)} {'is' if len(legacy) == 1 else 'are'} the "
                         f"deprecated form of road_side; give road_side alone")
    shield = legacy.get("safety_shield", True)
    model = legacy.get("conflict_model", "zones")
    _require(isinstance(shield, bool), "safety_shield", shield, "must be true or false")
    _require(model in ("zones", "box", "conservative"), "conflict_model", model,
             "must be one of ('zones', 'box', 'conservative')")
    out["road_side"] = legacy_road_side(shield, model)
    if notice:
        for name, value in legacy.items():
            if name not in _noticed:
                _noticed.add(name)
                print(f"notice: {name}={json.dumps(value)} is deprecated and will be removed: "
                      f"use road_side={out['road_side']}", file=sys.stderr)
    return out


def recorded_values(flat: Mapping[str, Any]) -> dict[str, Any]:
    """A flat configuration recorded by this version or an earlier one, in this version's names:
    the deprecated ones mapped silently (:func:`map_deprecated`), and ``warmup_driver=sumo`` for
    a recording made before the setting existed (SUMO drove every warm-up then)."""
    values = dict(flat)
    if "warmup_driver" not in values and "road_side" not in values:
        values["warmup_driver"] = "sumo"
    return map_deprecated(values, notice=False)


class DrivesEnv(Protocol):
    """What :func:`configure_env` reads of a policy: a policy instance, a
    ``cav_nodes.policies.TeamPolicy`` or a policy class (``cav_nodes.policies.policy_class``)."""

    @property
    def cav_driver(self) -> str: ...

    @property
    def scenario_overrides(self) -> Mapping[str, object]: ...


def configure_env(
    config: EnvConfig, policy: DrivesEnv, requested: Mapping[str, object] | None = None
) -> EnvConfig:
    """``config`` with what ``policy`` needs of the environment: its ``cav_driver`` and its
    ``scenario_overrides`` (the ``signal`` and ``overpass`` references fix ``junction_type``).

    A value that contradicts the policy's own raises ``ValueError`` naming the field and the
    policy: a field of ``requested`` (the values the user set, e.g. ``parse_overrides(--set)``,
    whether or not they equal the defaults) or a field of ``config`` that differs from its
    default. ``cav_driver`` is only checked in ``requested``; otherwise it is replaced (the
    evaluation always drove with the policy's own). Pure: nothing is generated or started.
    """
    requested = dict(requested or {})
    if "density" in requested:
        requested["density_veh_h_lane"] = requested.pop("density")
    wanted: dict[str, Any] = {"cav_driver": policy.cav_driver, **policy.scenario_overrides}
    scenario_names = {f.name for f in dataclasses.fields(ScenarioConfig)}
    env_names = {f.name for f in dataclasses.fields(EnvConfig)} - {"scenario"}
    unknown = sorted(set(wanted) - scenario_names - env_names)
    if unknown:
        raise ValueError(f"policy asks for unknown config value(s): {', '.join(unknown)}")
    name = getattr(policy, "name", type(policy).__name__)
    defaults = EnvConfig()
    for key, value in wanted.items():
        in_scenario = key in scenario_names
        current = getattr(config.scenario if in_scenario else config, key)
        default = getattr(defaults.scenario if in_scenario else defaults, key)
        if key in requested and requested[key] != value:
            given = requested[key]
        elif key != "cav_driver" and current != default and current != value:
            given = current
        else:
            continue
        raise ValueError(
            f"config value {key}={given!r} contradicts policy {name!r}, which runs with "
            f"{key}={value!r}: drop the setting or choose another policy"
        )
    scenario = dataclasses.replace(
        config.scenario, **{k: v for k, v in wanted.items() if k in scenario_names}
    )
    try:
        return dataclasses.replace(
            config, scenario=scenario, **{k: v for k, v in wanted.items() if k in env_names}
        )
    except ValueError as exc:  # the policy's needs and the scenario cannot go together
        raise ValueError(f"policy {name!r} cannot run in this scenario: {exc}") from None


def parse_overrides(pairs: list[str], flag: str = "--set") -> dict[str, Any]:
    """``NAME=VALUE`` strings to a dict, values read as JSON where possible (``5``, ``true``);
    a malformed pair is refused naming ``flag``."""
    overrides: dict[str, Any] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name:
            raise ValueError(f"{flag} {pair!r} is not NAME=VALUE")
        try:
            overrides[name] = json.loads(value)
        except json.JSONDecodeError:
            overrides[name] = value
    return overrides


def parse_number_list(text: str, flag: str, minimum: float | None = None,
                      maximum: float | None = None) -> list[float]:
    """A comma-separated list of numbers (``"150,300"``), each finite and within
    ``[minimum, maximum]`` where given; ``ValueError`` naming ``flag`` and the bad item."""
    values = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        try:
            value = float(item)
        except ValueError:
            raise ValueError(f"{flag} {text!r}: {item!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"{flag} {text!r}: {item!r} is not finite")
        if minimum is not None and value < minimum:
            raise ValueError(f"{flag} {text!r}: {item} is below {minimum:g}")
        if maximum is not None and value > maximum:
            raise ValueError(f"{flag} {text!r}: {item} is above {maximum:g}")
        values.append(value)
    if not values:
        raise ValueError(f"{flag} {text!r} names no value")
    return values
