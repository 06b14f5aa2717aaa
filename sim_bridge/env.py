"""The multi-agent intersection environment (pymarl-style interface) over real libsumo.

One step of 0.1 s is split as in sumo-rl: validate and apply the actions, run SUMO, observe
(slots, gaps, collisions), score (reward, metrics). Agent slot ``i`` is the front-most vehicle of
incoming lane ``i`` (see :mod:`cav_core.layout`) that has not yet left the junction; when it
reaches its exit edge it is handed back to SUMO and the vehicle behind it takes the slot.

Collisions: SUMO detects physical contact, junctions included (``collision.check-junctions``,
``collision.mingap-factor 0``) and removes the vehicles involved; on top of that, a slot vehicle
whose head-to-tail distance to its leader falls below ``collision_gap_m`` (the paper's 0.2 m)
has collided with it, and both are removed as well. Each event counts once, each vehicle is
penalised in the reward of the step it collided in, and the episode goes on (unless
``terminate_on_collision``). The slot passes to the next vehicle of the lane.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from cav_core.fallback import fallback_action
from cav_core.kinematics import next_speed
from cav_core.layout import OUT_EDGES, SLOT_BY_LANE, SLOTS
from cav_core.masks import MAX_BRAKE_MPS2, NOOP_ONLY_MASK, mask_row
from cav_core.observe import SlotObserver, sumo_angle_quaternion, v2x_entries
from cav_core.rewards import RewardWeights, road_reward, team_reward
from cav_core.shield import CONFLICTS, JunctionState, junction_state
from cav_core.spec import CavSpec
from cav_core.takeover import take_over
from cav_core.zones import (
    CANDIDATE,
    FOLLOWER,
    MAX_HOLD_S,
    POLICY,
    RELEASED,
    SUMO,
    Participant,
    ZoneDecision,
    ZoneTable,
    cleared_all,
    decide,
    follower_speed_cap,
)
from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS, NOOP_ACTION
from msgs_schema.observation import ObservationNormalisation
from msgs_schema.records import LOOKAHEAD_M, OdomReading
from msgs_schema.topics import sensed_gap
from sim_bridge.config import EnvConfig
from sim_bridge.conflicts import junction_conflicts, junction_geometry
from sim_bridge.metrics import EpisodeMetrics
from sim_bridge.scenario import ScenarioFiles, generate
from sim_bridge.sumo_sim import (
    ANGLE,
    DEFAULT_SPEED_MODE,
    FOLLOWING_SPEED_MODE,
    FUEL,
    ODOMETER,
    POSITION,
    ROAD,
    SPEED,
    SumoSimulation,
    VehicleState,
)

_NO_LEADER: tuple[str | None, float] = (None, math.inf)
LEADER_LOOKAHEAD_M = LOOKAHEAD_M
"""How far ahead a CAV senses its leader (the range sensor's ``max_range``)."""
FOLLOWER_MARGIN_M = 0.5
"""How far short of its hold point a held follower must always be able to stop
(:func:`cav_core.zones.follower_speed_cap`)."""


def spec_for(config: EnvConfig, files: ScenarioFiles) -> CavSpec:
    """The :class:`CavSpec` of a configuration and its generated scenario: what every CAV of
    that scenario must know (the one place it is built). The junction speed limits are read from
    the generated network (rule 6 of :mod:`cav_core.masks` keeps the CAVs to them)."""
    # TODO: join the module-level sim_bridge.conflicts import (kept here so that this change
    # touched spec_for alone while the rest of the module was being rewritten).
    from sim_bridge.conflicts import junction_speed_limits

    return CavSpec(
        junction_entry_m=files.junction_entry_m,
        step_length_s=config.step_length_s,
        v_max_mps=config.scenario.speed_limit_mps,
        mask_min_gap_m=config.mask_min_gap_m,
        stop_margin_m=config.mask_stop_margin_m,
        position_scale_m=config.scenario.arm_length_m,
        speed_scale_mps=config.scenario.speed_limit_mps,
        lookahead_m=LEADER_LOOKAHEAD_M,
        n_slots=config.n_agents,
        **CavSpec.layout_fields(config.obs),
        junction_speed_mps=junction_speed_limits(files.net),
    )


def _same_items(new: Sequence[object], old: Sequence[object]) -> bool:
    """Whether two lists hold the very same objects, position by position."""
    return len(new) == len(old) and all(a is b for a, b in zip(new, old, strict=True))


class IntersectionEnv:
    """pymarl-style environment: ``reset``, ``step(actions)``, ``get_obs``, ``get_state``,
    ``get_avail_actions``, ``get_env_info``.

    Args:
        config: scenario and episode settings (see :class:`EnvConfig`).
        scenario_dir: where generated SUMO files are cached (default: the user cache).
        sumo_output_dir: if set, SUMO writes tripinfo, collision and summary XML for every episode
            there, named by the episode's seed.
    """

    def __init__(
        self,
        config: EnvConfig | None = None,
        scenario_dir: Path | None = None,
        sumo_output_dir: Path | None = None,
    ) -> None:
        self.config = config if config is not None else EnvConfig()
        self.n_agents = self.config.n_agents
        self.n_actions = N_ACTIONS
        self.episode_limit = self.config.episode_steps
        self.reward_weights = RewardWeights(
            alpha_low_speed=self.config.alpha_low_speed,
            alpha_speed=self.config.alpha_speed,
            alpha_collision=self.config.alpha_collision,
            v_min_mps=self.config.v_min_mps,
            v_max_mps=self.config.scenario.speed_limit_mps,
        )
        self._road_reward = self.config.reward == "team"
        """The ``team`` reward over every vehicle on the road (:func:`road_reward`)."""
        self.files: ScenarioFiles = generate(
            self.config.scenario, scenario_dir, self.config.step_length_s
        )
        self.spec: CavSpec = spec_for(self.config, self.files)
        """What every CAV of this scenario knows (published by the bridge, stored in bags and
        checkpoints)."""
        self.normalisation: ObservationNormalisation = self.spec.normalisation
        self._observer = SlotObserver(self.spec)
        """:func:`cav_core.observe.observe` for every slot, in its per-step form."""
        self._sensed: list[tuple[str, float, float, float, float, float] | None] = (
            [None] * self.n_agents
        )
        """Each slot's ``(vid, x, y, qz, qw, speed)`` after the last step (``None``: empty)."""
        self._readings: list[OdomReading | None] | None = None
        self.sumo_output_dir = Path(sumo_output_dir) if sumo_output_dir is not None else None
        self._sim = SumoSimulation(
            self.files, self.config.scenario.idm_min_gap_m, LEADER_LOOKAHEAD_M
        )
        self._policy_driven = self.config.cav_driver == "policy"
        self._masked_fallback = self.config.safety_shield
        """The fallback takes an action of the mask (shield on) instead of SUMO's driving."""
        self._shielded = self._policy_driven and self.config.safety_shield
        """The junction shield holds slot vehicles at their stop lines."""
        self._v2x_policy = self._policy_driven and self.config.obs == "v2x"
        overpass = self.config.scenario.junction_type == "overpass"
        length_m = self.config.scenario.vehicle_length_m
        if overpass:
            self._conflicts: tuple[frozenset[int], ...] = (frozenset(),) * self.n_agents
        elif (self._shielded or self._v2x_policy) and self.config.conflict_model != "conservative":
            self._conflicts = junction_conflicts(self.files.net, vehicle_length_m=length_m)
        else:
            self._conflicts = CONFLICTS
        """The box rule's conflict table (``conflict_model``): read from the junction's geometry
        in the generated network (:mod:`sim_bridge.conflicts`), or the conservative layout rule;
        none at an overpass. Without the shield and V2X it is unused (and the network need not
        have a foe matrix)."""
        self._zone_table: ZoneTable | None = None
        """The zone road side's table (:mod:`cav_core.zones`; ``None``: the box rule, or no road
        side). An overpass has no conflicts: its table is empty."""
        if self._shielded and (overpass or self.config.conflict_model == "zones"):
            self._zone_table = (
                ZoneTable.without_conflicts(self.n_agents, length_m)
                if overpass
                else ZoneTable(
                    junction_geometry(self.files.net, vehicle_length_m=length_m).zones, length_m
                )
            )
        self._approach_m: list[float] = []
        """Length of each slot's incoming lane: where its arc coordinate is 0 (read at reset)."""
        self._zone_order: tuple[str, ...] = ()
        """The zone rule's order after the last step (its next ``previous_order``)."""
        self._followers: list[tuple[str, int, float]] = []
        """Vehicles behind a slot vehicle that the zone rule grants or holds: ``(vid, slot,
        route position)``, those within :attr:`_follower_horizon_m` of their hold point or past
        it."""
        self._follower_horizon_m = (
            self.config.scenario.speed_limit_mps ** 2 / (2.0 * MAX_BRAKE_MPS2)
            + 2.0 * self.config.scenario.speed_limit_mps * self.config.step_length_s
            + FOLLOWER_MARGIN_M
        )
        """Beyond this distance to its hold point a follower can stop there whatever its speed:
        the rule need not consider it."""
        self._holder_route_m: list[float] = []
        """Route position of each slot's vehicle (zone rule; set with the slots)."""
        self._capped: dict[str, float] = {}
        """Held followers whose speed the zone rule caps -> the cap in force."""
        self._following: set[str] = set()
        """Followers switched to car-following only (no junction right of way)."""
        self._held_steps: dict[str, int] = {}
        """Participants held before their hold point -> for how many steps in a row."""
        self.zone_decision: ZoneDecision | None = None
        """The zone rule's decision after the last step (``None`` under the box rule)."""
        self.seed: int | None = None
        self.steps = 0
        self.done = True
        self.holders: list[str | None] = [None] * self.n_agents
        """Vehicle id holding each slot (``None``: empty slot)."""
        self._leaders: list[tuple[str | None, float]] = [_NO_LEADER] * self.n_agents
        self.front_gaps_m: list[float] = [math.inf] * self.n_agents
        """Head-to-tail distance of each slot vehicle to its leader (``inf``: none/empty)."""
        self.obstacle_gaps_m: list[float] = [math.inf] * self.n_agents
        """Distance of each slot vehicle to the obstacle its mask keeps it able to stop short of:
        its leader, or its stop line while the shield holds it (what ``front_gap`` publishes)."""
        self._clearing: dict[str, int] = {}
        """Released vehicles whose rear is still inside the junction -> their origin slot."""
        self._controlled: dict[str, None] = {}
        """Slot vehicles that have not yet reached their exit edge, in the order they took their
        slots (a dict, not a set: a set's order follows the per-process string hash, and the
        order vehicles leave in one step is the order their delays are summed)."""
        self._driven: dict[str, None] = {}
        """Slot vehicles the policy drives (speed mode 0): all of them without the shield; under
        it, those taken over (:mod:`cav_core.takeover`), the others SUMO drives for now."""
        self._deferred_slots: list[int] = []
        """Occupied slots whose vehicle SUMO still drives (shield on), after the last step."""
        self._ever_deferred: set[str] = set()
        """Vehicles of this episode that SUMO drove in their slot for a while (the record's
        ``deferred_vehicles``)."""
        self._v2x = self.config.obs == "v2x"
        """Observations carry the V2X entries (:data:`msgs_schema.observation.V2X_OBS_FIELDS`)."""
        self.obs_dim = self.spec.obs_dim
        """Entries of one agent's observation (10 paper, 48 v2x)."""
        self._empty_observation = (0.0,) * self.obs_dim
        self.junction: JunctionState | None = None
        """The road side's decisions after the last step (``None`` when neither the shield nor
        the V2X observation needs them): what ``/intersection/junction`` publishes."""
        self._obs = np.zeros((self.n_agents, self.obs_dim), dtype=np.float32)
        self._avail = np.zeros((self.n_agents, N_ACTIONS), dtype=np.int8)
        self._mask_rows: list[list[int]] = [[0] * N_ACTIONS for _ in range(self.n_agents)]
        """The rows of ``_avail`` as plain lists (validation and the fallback read them)."""
        self._obs_rows: list[tuple[float, ...]] = []
        """The rows ``_obs`` was built from."""
        self._noop_avail = np.zeros((self.n_agents, N_ACTIONS), dtype=np.int8)
        self._noop_avail[:, NOOP_ACTION] = 1
        self._demand = self.config.scenario.density_veh_h_lane * self.n_agents
        """Demand of all incoming lanes together, veh/h (one incoming lane per slot)."""
        self.metrics = EpisodeMetrics(self.config.step_length_s, demand_veh_h=self._demand)

    # ------------------------------------------------------------------ pymarl interface
    def reset(self, seed: int | None = None) -> tuple[list[np.ndarray], np.ndarray]:
        """Start a fresh simulation seeded with ``seed`` (default: previous seed + 1, first 0).

        Returns ``(obs, state)`` like pymarl's ``MultiAgentEnv.reset``.
        """
        if seed is None:
            seed = 0 if self.seed is None else self.seed + 1
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed {seed!r} must be a non-negative int")
        self.seed = int(seed)
        self._sim.start(self.seed, self.sumo_output_dir, tag=f"_seed{self.seed}")
        self.steps = 0
        self.done = False
        self.holders = [None] * self.n_agents
        self._controlled = {}
        self._driven = {}
        self._ever_deferred = set()
        self._deferred_slots = []
        self._clearing = {}
        self._zone_order = ()
        self._followers = []
        self._capped = {}
        self._following = set()
        self._held_steps = {}
        self.zone_decision = None
        if self._zone_table is not None and not self._approach_m:
            self._approach_m = [
                self._sim.lane_length(SLOTS[slot].in_lane) for slot in range(self.n_agents)
            ]
        self.metrics = EpisodeMetrics(self.config.step_length_s, demand_veh_h=self._demand)
        # Time 0 -> first step: vehicles with depart=0 are inserted by SUMO's first step.
        for _ in range(1 + self.config.warmup_steps):
            self._sim.step()
            self._mark_left()
        self._assign_slots()
        self._observe()
        return self.get_obs(), self.get_state()

    def step(
        self, actions: Sequence[int], fallback_slots: Collection[int] = ()
    ) -> tuple[float, bool, dict[str, Any]]:
        """Apply one action per agent, advance 0.1 s and return ``(reward, terminated, info)``.

        ``fallback_slots`` are driven for this step by the safe fallback instead of their action
        (used by the ROS bridge for a late or invalid command); their entries in ``actions`` are
        ignored. With the safety shield on, the fallback is an action of the slot's own mask
        (:func:`cav_core.fallback.fallback_action`), so it keeps the road side's hold and the
        stopping rule; without the shield it is SUMO's car-following with its safety checks on.

        ``info`` holds ``truncated`` (the step limit was reached: bootstrap from it),
        ``fallback_slots`` (occupied slots the fallback drove),
        ``episode_limit`` (pymarl's name for the same), ``collisions`` (events this step),
        ``collided_slots`` and, at the episode's end, ``episode`` with the metrics record.

        Raises ``ValueError`` naming the agent for a wrong number of actions, an index out of
        range or an unavailable action; nothing reaches SUMO in that case.
        """
        if self.done:
            raise RuntimeError("the episode is over: call reset() before step()")
        fallback = sorted(
            s for s in set(fallback_slots) if 0 <= s < self.n_agents and self.holders[s]
        )
        chosen = self._validate(actions, skip=fallback)
        acting = list(self.holders)
        commanded = [0.0] * self.n_agents
        raw = self._sim.raw
        dt, v_max = self.config.step_length_s, self.config.scenario.speed_limit_mps
        driven = self._driven
        for slot, vid in enumerate(acting):
            if vid is None:
                continue
            speed = raw[vid][SPEED]
            if self._policy_driven and vid not in driven:
                commanded[slot] = speed  # SUMO drives it until it is taken over
            elif slot in fallback and not self._masked_fallback:
                commanded[slot] = speed
                if self._policy_driven:
                    self._sim.release_speed(vid)
            elif self._policy_driven:
                action = (
                    fallback_action(self._mask_rows[slot]) if slot in fallback else chosen[slot]
                )
                commanded[slot] = next_speed(speed, ACCELERATIONS_MPS2[action], dt, v_max)
                self._sim.command_speed(vid, commanded[slot])
            else:
                commanded[slot] = speed
        sumo_collisions = self._sim.step()
        self.steps += 1
        if self._policy_driven and not self._masked_fallback:
            for slot in fallback:
                if acting[slot] in self._sim.raw:
                    self._sim.resume_control(cast(str, acting[slot]))
        pairs = [(c.collider, c.victim) for c in sumo_collisions]
        crossed = self._mark_left()
        self._assign_slots()
        pairs += self._distance_collisions({p for pair in pairs for p in pair})
        collided = {vid for pair in pairs for vid in pair}
        if collided:
            self._assign_slots()
        self._observe()

        raw = self._sim.raw
        speeds_after = [
            raw[vid][SPEED] if vid in raw else commanded[slot]
            for slot, vid in enumerate(acting)
            if vid is not None
        ]
        collided_slots = [slot for slot, vid in enumerate(acting) if vid in collided]
        on_road = raw.values()
        road_speeds = [r[SPEED] for r in on_road]
        if self._road_reward:
            reward = road_reward(road_speeds, len(collided), self.n_agents, self.reward_weights)
        else:
            reward = team_reward(
                speeds_after,
                [vid in collided for vid in acting if vid is not None],
                [True] * len(speeds_after),
                self.reward_weights,
            )
        self.metrics.add_step(
            road_speeds,
            [r[FUEL] for r in on_road],
            [sensed[5] for sensed in self._sensed if sensed is not None],
            pairs,
            crossed,
            reward,
        )
        terminated = bool(pairs) and self.config.terminate_on_collision
        truncated = not terminated and self.steps >= self.episode_limit
        self.done = terminated or truncated
        info: dict[str, Any] = {
            "truncated": truncated,
            "episode_limit": truncated,
            "collisions": len(pairs),
            "collided_slots": collided_slots,
            "fallback_slots": fallback,
        }
        if self.done:
            queue = 0
            for vid, road_id, _ in self._sim.road_and_position():
                if road_id not in OUT_EDGES:
                    queue += 1
                    if vid not in self.metrics.time_loss_s:
                        self.metrics.time_loss_s[vid] = self._sim.time_loss(vid)
            self.metrics.queue_end_veh = queue
            self.metrics.deferred_vehicles = len(self._ever_deferred)
            self.metrics.backlog_end_veh = self._sim.pending_count()
            info["episode"] = self.metrics.summary()
        return reward, terminated, info

    def get_obs(self) -> list[np.ndarray]:
        """Per-agent observations, each shape ``(obs_dim,)`` float32 (layout: msgs_schema)."""
        return [row.copy() for row in self._obs]

    def get_obs_agent(self, agent_id: int) -> np.ndarray:
        return self._obs[agent_id].copy()

    def get_obs_size(self) -> int:
        return self.obs_dim

    def get_state(self) -> np.ndarray:
        """Global state for the mixer: all observations concatenated, ``(n_agents * obs_dim,)``."""
        return self._obs.reshape(-1).copy()

    def get_state_size(self) -> int:
        return self.n_agents * self.obs_dim

    def get_avail_actions(self) -> list[np.ndarray]:
        """Per-agent action masks, each shape ``(N_ACTIONS,)`` int8 (rule: cav_core.masks)."""
        return [row.copy() for row in self._avail]

    def get_avail_agent_actions(self, agent_id: int) -> np.ndarray:
        return self._avail[agent_id].copy()

    def policy_slots(self) -> list[int]:
        """Occupied slots whose vehicle the policy drives now (under the shield: taken over;
        the others SUMO drives until :mod:`cav_core.takeover` lets the road side take them)."""
        if not self._policy_driven:
            return []
        deferred = self._deferred_slots
        return [s for s, vid in enumerate(self.holders) if vid is not None and s not in deferred]

    def deferred_slots(self) -> list[int]:
        """Occupied slots whose vehicle SUMO still drives although the policy drives the CAVs
        (the shield could not take it over yet); ``[]`` when the policy drives nobody."""
        if not self._policy_driven:
            return []
        deferred = self._deferred_slots
        return [s for s, vid in enumerate(self.holders) if vid is not None and s in deferred]

    def paper_masks(self) -> np.ndarray:
        """The paper's masks of the slots now, ``(n_agents, N_ACTIONS)`` int8: rules 1-4 of
        :mod:`cav_core.masks` on the leader's gap alone, without the shield's stop lines and
        stopping rule. What a policy would choose under it, against what it chose under
        :meth:`get_avail_actions`, counts the shield's interventions."""
        masks = np.zeros((self.n_agents, N_ACTIONS), dtype=np.int8)
        spec = self.spec
        for slot, sensed in enumerate(self._sensed):
            masks[slot] = (
                mask_row(True, sensed[5], sensed_gap(self.front_gaps_m[slot]), spec.step_length_s,
                         spec.v_max_mps, spec.mask_min_gap_m, None)
                if sensed is not None else NOOP_ONLY_MASK
            )
        return masks

    def get_total_actions(self) -> int:
        return N_ACTIONS

    def get_env_info(self) -> dict[str, Any]:
        """Dimensions in pymarl's keys, plus the action table and observation normalisation."""
        return {
            "state_shape": self.get_state_size(),
            "obs_shape": self.obs_dim,
            "n_actions": N_ACTIONS,
            "n_agents": self.n_agents,
            "episode_limit": self.episode_limit,
            "accelerations_mps2": list(ACCELERATIONS_MPS2),
            "obs_normalisation": self.normalisation.as_dict(),
            "step_length_s": self.config.step_length_s,
            "spec": self.spec.as_dict(),
        }

    def get_stats(self) -> dict[str, Any]:
        return self.metrics.summary()

    def close(self) -> None:
        """Close SUMO (flushing its output files)."""
        self._sim.close()
        self.done = True

    # ------------------------------------------------------------------ internals
    @property
    def sumo(self) -> SumoSimulation:
        """The libsumo adapter, for scripted situations (tests, demonstrations)."""
        return self._sim

    def slot_state(self, slot: int) -> VehicleState | None:
        """State of the vehicle holding ``slot`` after the last step (``None``: empty slot)."""
        vid = self.holders[slot]
        return self._sim.slot_state(vid) if vid is not None else None

    @property
    def vehicle_ids(self) -> list[str]:
        """Vehicles on the road after the last step."""
        return list(self._sim.raw)

    def _validate(self, actions: Sequence[int], skip: Collection[int] = ()) -> list[int]:
        if len(actions) != self.n_agents:
            raise ValueError(f"expected {self.n_agents} actions, got {len(actions)}")
        rows = self._mask_rows
        chosen = []
        for agent, action in enumerate(actions):
            if agent in skip:
                chosen.append(NOOP_ACTION)
                continue
            if type(action) is int and 0 <= action < N_ACTIONS and rows[agent][action]:
                chosen.append(action)  # the common case, decided as below
                continue
            if isinstance(action, (bool, np.bool_)) or not isinstance(
                action, (int, np.integer)
            ):
                raise ValueError(f"agent {agent}: action {action!r} is not an integer index")
            if not 0 <= action < N_ACTIONS:
                raise ValueError(f"agent {agent}: action {action} is out of range [0, {N_ACTIONS})")
            if not rows[agent][action]:
                available = [i for i, ok in enumerate(rows[agent]) if ok]
                raise ValueError(
                    f"agent {agent}: action {action} ({ACCELERATIONS_MPS2[action]:+} m/s^2) is not "
                    f"available; available: {available}"
                )
            chosen.append(int(action))
        return chosen

    def _mark_left(self) -> int:
        """Release slot vehicles that reached their exit edge; return how many vehicles crossed."""
        raw = self._sim.raw
        done = [vid for vid in self._controlled if vid not in raw or raw[vid][ROAD] in OUT_EDGES]
        zones = self._zone_table is not None
        crossed = 0
        for vid in done:
            self._controlled.pop(vid, None)
            self._driven.pop(vid, None)
            if vid in raw:  # reached its exit edge (the others collided and were removed)
                crossed += 1
                self._clearing[vid] = SLOT_BY_LANE[self._sim.departed_lane[vid]]
                self.metrics.time_loss_s[vid] = self._sim.time_loss(vid)
                if zones:
                    self._sim.release_control(
                        vid, self._policy_driven, speed_mode=FOLLOWING_SPEED_MODE
                    )
                else:
                    self._sim.release_control(
                        vid, self._policy_driven,
                        track_position=self._shielded or self._v2x_policy,
                    )
        return crossed

    def _assign_slots(self) -> None:
        """Give each slot to the front-most vehicle of its incoming lane (largest distance from
        the lane's start) that has not reached its exit edge; take control of newcomers."""
        best_pos = [-math.inf] * self.n_agents
        holders: list[str | None] = [None] * self.n_agents
        departed_lane = self._sim.departed_lane
        offsets = self._sim.route_offset_m
        released = self._clearing
        queued: list[tuple[str, int, float]] = []
        vid: str | None
        for vid, r in self._sim.raw.items():
            if r[ROAD] in OUT_EDGES or vid in released:
                continue
            slot = SLOT_BY_LANE.get(departed_lane[vid])
            if slot is None:
                continue
            route_pos = offsets[vid] + r[ODOMETER]
            if route_pos > best_pos[slot]:
                best_pos[slot] = route_pos
                holders[slot] = vid
            if self._zone_table is not None:
                queued.append((vid, slot, route_pos))
        if self._zone_table is not None:
            hold, approach = self._zone_table.hold_point_m, self._approach_m
            horizon = self._follower_horizon_m
            self._followers = [
                (vid, slot, route_pos) for vid, slot, route_pos in queued
                if vid != holders[slot] and hold[slot] - (route_pos - approach[slot]) < horizon
            ]
            self._holder_route_m = best_pos
        for vid in holders:
            if vid is not None and vid not in self._controlled:
                # Under the shield the policy drives a vehicle only once it is taken over
                # (:mod:`cav_core.takeover`, in :meth:`_observe`); until then SUMO does.
                immediate = self._policy_driven and not self._shielded
                self._sim.take_control(vid, immediate)
                self._controlled[vid] = None
                if immediate:
                    self._driven[vid] = None
        self.holders = holders
        leader_of = self._sim.leader
        self._leaders = [leader_of(vid) if vid is not None else _NO_LEADER for vid in holders]
        self.front_gaps_m = [gap for _, gap in self._leaders]

    def _distance_collisions(self, already: set[str]) -> list[tuple[str, str]]:
        """The paper's criterion on slot vehicles; removes both vehicles of each new event."""
        pairs = []
        for slot, vid in enumerate(self.holders):
            if vid is None or vid in already:
                continue
            if self.front_gaps_m[slot] >= self.config.collision_gap_m:
                continue
            leader = self._leaders[slot][0]
            assert leader is not None  # a finite front gap means a leader
            pairs.append((vid, leader))
            for gone in (vid, leader):
                if gone is not None and gone in self._sim.raw:
                    self._sim.remove(gone)
                    already.add(gone)
                    self._controlled.pop(gone, None)
                    self._driven.pop(gone, None)
        return pairs

    def _observe(self) -> None:
        """Observations, masks, obstacle gaps and readings of the slots after a step.

        Each slot's observation and mask are :func:`cav_core.observe.observe` of its reading and
        obstacle gap, computed by its per-step form :class:`~cav_core.observe.SlotObserver`."""
        raw = self._sim.raw
        tracked = self._sim.tracked
        observer = self._observer
        sensed: list[tuple[str, float, float, float, float, float] | None] = []
        for vid in self.holders:
            if vid is None:
                sensed.append(None)
                continue
            t = tracked[vid]
            x, y = t[POSITION]
            qz, qw = sumo_angle_quaternion(t[ANGLE])
            sensed.append((vid, x, y, qz, qw, raw[vid][SPEED]))
        self._sensed = sensed
        self._readings = None
        gaps = self.obstacle_gaps_m = list(self.front_gaps_m)
        deferred: list[int] = []
        junction: JunctionState | None = None
        if self._zone_table is not None:
            junction, deferred = self._zone_road_side(sensed)
            gaps = self.obstacle_gaps_m = [
                min(leader, line) for leader, line in zip(gaps, junction.obstacles, strict=True)
            ]
        elif self._shielded or self._v2x:
            stop_lines = [
                observer.stop_line_distance_m(slot, v[1], v[2]) if v is not None else math.inf
                for slot, v in enumerate(sensed)
            ]
            occupied = [v is not None for v in sensed]
            speeds = [v[5] if v is not None else 0.0 for v in sensed]
            clearing = self._clearing_slots()
            driven = self._driven
            if self._shielded and any(v is not None and v[0] not in driven for v in sensed):
                admitted = take_over(
                    occupied, [v is not None and v[0] in driven for v in sensed], stop_lines,
                    speeds, clearing, self._conflicts,
                )
                for slot, v in enumerate(sensed):
                    if v is None or v[0] in driven:
                        continue
                    if admitted[slot]:
                        self._sim.command_control(v[0])
                        driven[v[0]] = None
                    else:
                        deferred.append(slot)
                        self._ever_deferred.add(v[0])
            junction = junction_state(
                occupied, stop_lines, speeds, clearing, conflicts=self._conflicts,
                sumo_driven=deferred,
            )
            if self._shielded:
                pairs = zip(gaps, junction.obstacles, strict=True)
                gaps = self.obstacle_gaps_m = [min(leader, line) for leader, line in pairs]
        self._deferred_slots = deferred
        self.junction = junction
        obs_rows: list[tuple[float, ...]] = []
        mask_rows: list[list[int]] = []
        empty = self._empty_observation
        v2x_junction = junction if self._v2x else None
        if v2x_junction is not None:
            peers = [(v[1], v[2], v[5]) if v is not None else None for v in sensed]
        for slot, v in enumerate(sensed):
            if v is None:
                obs_rows.append(empty)
                mask_rows.append(NOOP_ONLY_MASK)
                continue
            obs, mask = observer.observe(slot, v[1], v[2], v[3], v[4], v[5], gaps[slot])
            if v2x_junction is not None:
                obs = obs + v2x_entries(self.spec, slot, peers, v2x_junction)
            obs_rows.append(obs)
            mask_rows.append(NOOP_ONLY_MASK if slot in deferred else mask)
        # Rows the observer handed back unchanged (the same objects) leave the arrays as they are.
        if not _same_items(obs_rows, self._obs_rows):
            self._obs = np.array(obs_rows, dtype=np.float32)
            self._obs_rows = obs_rows
        if self._policy_driven:
            if not _same_items(mask_rows, self._mask_rows):
                self._avail = np.array(mask_rows, dtype=np.int8)
                self._mask_rows = mask_rows
        else:
            self._mask_rows = [NOOP_ONLY_MASK] * self.n_agents
            self._avail = self._noop_avail  # never written: get_* hand out copies

    def _zone_road_side(
        self, sensed: Sequence[tuple[str, float, float, float, float, float] | None]
    ) -> tuple[JunctionState, list[int]]:
        """The zone rule of :mod:`cav_core.zones` on the state after a step: takes vehicles
        over, caps the followers, marks the slot vehicles to release at the next step and returns
        the junction state (obstacles at zone entries) and the deferred slots.

        Arc positions come from SUMO's odometer (route position minus the incoming lane's
        length), for slot vehicles, released ones and followers alike."""
        table = cast(ZoneTable, self._zone_table)
        raw = self._sim.raw
        offsets = self._sim.route_offset_m
        approach = self._approach_m
        driven = self._driven
        participants: list[Participant] = []
        holder_route = self._holder_route_m
        for slot, v in enumerate(sensed):
            if v is None:
                continue
            vid = v[0]
            front = holder_route[slot] - approach[slot]
            participants.append(
                Participant(vid, slot, front, v[5], POLICY if vid in driven else CANDIDATE)
            )
        for vid, slot in list(self._clearing.items()):
            r = raw.get(vid)
            front = offsets[vid] + r[ODOMETER] - approach[slot] if r is not None else 0.0
            if r is None or cleared_all(table, slot, front):
                del self._clearing[vid]
                continue
            participants.append(Participant(vid, slot, front, r[SPEED], RELEASED))
        previous = set(self._zone_order)
        hold = table.hold_point_m
        for vid, slot, route_pos in self._followers:
            front = route_pos - approach[slot]
            # One past its hold point that the rule never had (a queue spilled into the junction
            # before a warm start) is SUMO's to resolve.
            driver = SUMO if front > hold[slot] and vid not in previous else FOLLOWER
            participants.append(Participant(vid, slot, front, raw[vid][SPEED], driver))
        dt = self.config.step_length_s
        overdue = [vid for vid, steps in self._held_steps.items() if steps * dt >= MAX_HOLD_S]
        decision = decide(participants, table, self._zone_order, overdue=overdue,
                          v_max_mps=self.config.scenario.speed_limit_mps)
        held_steps = {}
        for p in participants:
            if p.vid in decision.held:
                held_steps[p.vid] = self._held_steps.get(p.vid, 0) + 1
        self._held_steps = held_steps
        self._zone_order = decision.order
        self.zone_decision = decision
        n = self.n_agents
        obstacles = [math.inf] * n
        granted = [False] * n
        inside = [False] * n
        rank = [-1] * n
        waiting = [0] * n
        wait_s = [0.0] * n
        deferred: list[int] = []
        slot_of = {v[0]: slot for slot, v in enumerate(sensed) if v is not None}
        place = 0
        for vid in decision.order:
            found = slot_of.get(vid)
            if found is None:
                continue
            rank[found] = place
            place += 1
        for p in participants:
            if p.driver == RELEASED or p.vid not in slot_of:
                continue
            vid, slot = p.vid, p.slot
            if vid in decision.taken_over:
                self._sim.command_control(vid)
                driven[vid] = None
            if vid in decision.deferred:
                if vid in self._following:  # SUMO drives it with its junction checks again
                    self._sim.set_speed_mode(vid, DEFAULT_SPEED_MODE)
                    self._following.discard(vid)
                deferred.append(slot)
                self._ever_deferred.add(vid)
                inside[slot] = True
                continue
            obstacles[slot] = decision.obstacle_m[vid]
            waiting[slot] = decision.waiting_for[vid]
            wait_s[slot] = decision.wait_s.get(vid, 0.0)
            inside[slot] = vid in decision.committed
            granted[slot] = not inside[slot] and vid in decision.clear
        deferred.sort()
        self._cap_followers(table, decision)
        junction = JunctionState(obstacles, granted, inside, rank, waiting, wait_s)
        return junction, deferred

    def _cap_followers(self, table: ZoneTable, decision: ZoneDecision) -> None:
        """Apply the rule to the followers: a held one is capped so that it can always stop short
        of its hold point (it then never reaches it ungranted); a granted one drives on behind
        its leader with car-following only, so a lane's queue crosses as a platoon."""
        raw = self._sim.raw
        dt = self.config.step_length_s
        capped, following = self._capped, self._following
        for vid in [v for v in capped if v not in raw or v in self._controlled]:
            del capped[vid]  # gone, or now a slot vehicle (its type, and cap, were replaced)
        following.intersection_update(raw)
        for vid, _, _ in self._followers:
            obstacle = decision.obstacle_m.get(vid)
            if obstacle is None:
                continue  # SUMO's to resolve (it was inside before the rule saw it)
            if vid not in following:
                self._sim.set_speed_mode(vid, FOLLOWING_SPEED_MODE)
                following.add(vid)
            if obstacle == math.inf:  # granted: drive on behind its leader
                if vid in capped:
                    self._sim.cap_speed(vid, None)
                    del capped[vid]
                continue
            cap = follower_speed_cap(obstacle, raw[vid][SPEED], dt, FOLLOWER_MARGIN_M)
            if capped.get(vid) != cap:
                self._sim.cap_speed(vid, cap)
                capped[vid] = cap

    @property
    def readings(self) -> list[OdomReading | None]:
        """Each slot's own odometry after the last step, as the bridge publishes it (stamp 0,
        SUMO's vehicle id; ``None``: empty slot). Built on first use after each step."""
        if self._readings is None:
            self._readings = [
                OdomReading(0, *v) if v is not None else None for v in self._sensed
            ]
        return self._readings

    def _clearing_slots(self) -> list[int]:
        """Origin slots of released vehicles still in the junction; forgets those that left it.

        A released vehicle's front is on its exit edge; it has left the junction once its front is
        a vehicle length (plus 0.5 m) beyond the junction's edge.
        """
        raw = self._sim.raw
        clear_at = self.files.junction_entry_m + self.config.scenario.vehicle_length_m + 0.5
        for vid in list(self._clearing):
            if vid not in raw:
                del self._clearing[vid]
                continue
            x, y = self._sim.position(vid)
            if max(abs(x), abs(y)) >= clear_at:
                del self._clearing[vid]
                self._sim.untrack(vid)
        return list(self._clearing.values())

    @property
    def occupied(self) -> list[bool]:
        """Whether each slot holds a vehicle now."""
        return [vid is not None for vid in self.holders]
