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
from cav_core.initial import initial_speed
from cav_core.kinematics import next_speed
from cav_core.layout import OUT_EDGES, SLOT_BY_LANE
from cav_core.masks import checked_actions, paper_masks
from cav_core.observe import SlotObserver
from cav_core.rewards import RewardWeights, road_reward, team_reward
from cav_core.shield import JunctionState
from cav_core.spec import CavSpec
from cav_core.zones import ZoneDecision
from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS
from msgs_schema.observation import ObservationNormalisation
from msgs_schema.records import OdomReading
from sim_bridge.cav_spec import LEADER_LOOKAHEAD_M, spec_for
from sim_bridge.config import EnvConfig
from sim_bridge.metrics import EpisodeMetrics
from sim_bridge.obs_rows import ObservationRows, Sensed
from sim_bridge.road_side import RoadSide, RoadSideContext, build_road_side
from sim_bridge.scenario import INITIAL_VEHICLE_PREFIX, ScenarioFiles, generate
from sim_bridge.sumo_sim import (
    FUEL,
    ODOMETER,
    ROAD,
    SPEED,
    SumoSimulation,
    VehicleState,
)

_NO_LEADER: tuple[str | None, float] = (None, math.inf)

class IntersectionEnv:
    """pymarl-style environment: ``reset``, ``step(actions)``, ``get_obs``, ``get_state``,
    ``get_avail_actions``, ``get_env_info``.

    The road side (``road_side``, :mod:`sim_bridge.road_side`) decides after every step who may
    enter the junction; the environment keeps the slots, actions, stepping, observations,
    rewards and metrics. With ``warmup_steps`` and ``warmup_driver=policy`` the first
    ``warmup_steps`` calls of :meth:`step` are the warm-up (:attr:`warming_up`): driven like any
    other step, but neither scored nor counted; the episode's step 0 is the state after them.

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
        self._sensed: list[Sensed | None] = [None] * self.n_agents
        """Each slot's ``(vid, x, y, qz, qw, speed)`` after the last step (``None``: empty)."""
        self._readings: list[OdomReading | None] | None = None
        self.sumo_output_dir = Path(sumo_output_dir) if sumo_output_dir is not None else None
        self._sim = SumoSimulation(
            self.files, self.config.scenario.idm_min_gap_m, LEADER_LOOKAHEAD_M
        )
        self._policy_driven = self.config.cav_driver == "policy"
        self.road_side: RoadSide = build_road_side(
            RoadSideContext(self.config, self.files, self._sim, self._observer)
        )
        """The rule that keeps conflicting movements apart (``road_side``)."""
        self._shielded = self.road_side.holds
        """The road side holds slot vehicles: SUMO drives a newcomer until it is taken over."""
        self._masked_fallback = self.road_side.holds
        """The fallback takes an action of the mask (a road side) instead of SUMO's driving."""
        self._policy_warmup = self._policy_driven and self.config.warmup_driver == "policy"
        """The warm-up runs through :meth:`step` (the policy drives it under the road side)
        rather than as SUMO-driven steps inside :meth:`reset`."""
        self._demand = self.config.scenario.density_veh_h_lane * self.n_agents
        """Demand of all incoming lanes together, veh/h (one incoming lane per slot)."""
        self.seed: int | None = None
        self._clear_episode()
        self.done = True
        self._v2x = self.config.obs == "v2x"
        """Observations carry the V2X entries (:data:`msgs_schema.observation.V2X_OBS_FIELDS`)."""
        self.obs_dim = self.spec.obs_dim
        """Entries of one agent's observation (10 paper, 49 v2x)."""
        self._rows = ObservationRows(self._observer, self.n_agents, self._policy_driven)
        """The slots' observation and mask arrays after the last step."""

    def _clear_episode(self) -> None:
        """The state of a run that lasts one episode, as before its first step."""
        self._warmup_left = 0
        """Warm-up steps still to run before step 0 (policy-driven warm-up only)."""
        self.steps = 0
        """Scored steps of this episode (the warm-up's are not counted)."""
        self.holders: list[str | None] = [None] * self.n_agents
        """Vehicle id holding each slot (``None``: empty slot)."""
        self._leaders: list[tuple[str | None, float]] = [_NO_LEADER] * self.n_agents
        self.front_gaps_m: list[float] = [math.inf] * self.n_agents
        """Head-to-tail distance of each slot vehicle to its leader (``inf``: none/empty)."""
        self.obstacle_gaps_m: list[float] = [math.inf] * self.n_agents
        """Distance of each slot vehicle to the obstacle its mask keeps it able to stop short of:
        its leader, or its stop line while the road side holds it (what ``front_gap``
        publishes)."""
        self._controlled: dict[str, None] = {}
        """Slot vehicles that have not yet reached their exit edge, in the order they took their
        slots (a dict, not a set: a set's order follows the per-process string hash, and the
        order vehicles leave in one step is the order their delays are summed)."""
        self._driven: dict[str, None] = {}
        """Slot vehicles the policy drives (speed mode 0): all of them without a road side;
        under one, those it took over, the others SUMO drives for now."""
        self._deferred_slots: list[int] = []
        """Occupied slots whose vehicle SUMO still drives (road side), after the last step."""
        self._ever_deferred: set[str] = set()
        """Vehicles of this episode that SUMO drove in their slot for a while (the record's
        ``deferred_vehicles``)."""
        self.junction: JunctionState | None = None
        """The road side's decisions after the last step (``None`` when no road side speaks):
        what ``/intersection/junction`` publishes."""
        self.metrics = EpisodeMetrics(self.config.step_length_s, demand_veh_h=self._demand)

    # ------------------------------------------------------------------ pymarl interface
    def reset(self, seed: int | None = None) -> tuple[list[np.ndarray], np.ndarray]:
        """Start a fresh simulation seeded with ``seed`` (default: previous seed + 1, first 0).

        With ``warmup_driver=sumo`` (or SUMO driving the CAVs) SUMO runs the ``warmup_steps``
        here; with ``warmup_driver=policy`` the returned state is the warm-up's first and the
        next ``warmup_steps`` calls of :meth:`step` are the warm-up (:attr:`warming_up`).

        Returns ``(obs, state)`` like pymarl's ``MultiAgentEnv.reset``.
        """
        if seed is None:
            seed = 0 if self.seed is None else self.seed + 1
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed {seed!r} must be a non-negative int")
        self.seed = int(seed)
        self._sim.start(self.seed, self.sumo_output_dir, tag=f"_seed{self.seed}")
        self._clear_episode()
        self.done = False
        self.road_side.reset()
        sumo_warmup = 0 if self._policy_warmup else self.config.warmup_steps
        self._warmup_left = self.config.warmup_steps - sumo_warmup
        # Time 0 -> first step: vehicles with depart=0 are inserted by SUMO's first step.
        self._sim.step()
        self._mark_left()
        if self.config.initial_speed == "random":
            self._draw_initial_speeds()
        for _ in range(sumo_warmup):
            self._sim.step()
            self._mark_left()
        self._assign_slots()
        self._observe()
        return self.get_obs(), self.get_state()

    def _draw_initial_speeds(self) -> None:
        """``initial_speed=random``: every vehicle placed at time 0 starts at its own speed,
        uniform in ``[v_min_mps, speed_limit_mps]`` (:func:`cav_core.initial.initial_speed`)."""
        low, high = self.config.v_min_mps, self.config.scenario.speed_limit_mps
        for vid in list(self._sim.raw):
            if vid.startswith(INITIAL_VEHICLE_PREFIX):
                self._sim.set_current_speed(vid, initial_speed(self.seed or 0, vid, low, high))

    @property
    def warming_up(self) -> bool:
        """Whether the state now is part of the warm-up: the next :meth:`step` is simulated but
        neither scored nor counted (its transition is no training data)."""
        return self._warmup_left > 0

    @property
    def step_index(self) -> int:
        """The index of the state now within the episode: ``0`` is the first scored state, the
        warm-up's states count up from ``-warmup_steps`` (policy-driven warm-up)."""
        return self.steps - self._warmup_left

    def step(
        self, actions: Sequence[int], fallback_slots: Collection[int] = ()
    ) -> tuple[float, bool, dict[str, Any]]:
        """Apply one action per agent, advance 0.1 s and return ``(reward, terminated, info)``.

        ``fallback_slots`` are driven for this step by the safe fallback instead of their action
        (used by the ROS bridge for a late or invalid command); their entries in ``actions`` are
        ignored. Under a road side the fallback is an action of the slot's own mask
        (:func:`cav_core.fallback.fallback_action`), so it keeps the road side's hold and the
        stopping rule; without one it is SUMO's car-following with its safety checks on.

        ``info`` holds ``warmup`` (this step was part of the warm-up: not scored, never the
        episode's end), ``truncated`` (the step limit was reached: bootstrap from it),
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
        chosen = checked_actions(actions, self._rows.mask_rows, skip=fallback)
        acting = list(self.holders)
        commanded = self._apply_actions(acting, chosen, fallback)
        pairs, crossed = self._advance(acting, fallback)
        collided = {vid for pair in pairs for vid in pair}
        raw = self._sim.raw
        road_speeds = [r[SPEED] for r in raw.values()]
        if self._road_reward:
            reward = road_reward(road_speeds, len(collided), self.n_agents, self.reward_weights)
        else:
            speeds_after = [
                raw[vid][SPEED] if vid in raw else commanded[slot]
                for slot, vid in enumerate(acting) if vid is not None
            ]
            reward = team_reward(
                speeds_after, [vid in collided for vid in acting if vid is not None],
                [True] * len(speeds_after), self.reward_weights,
            )
        info: dict[str, Any] = {
            "warmup": self._warmup_left > 0,
            "collisions": len(pairs),
            "collided_slots": [slot for slot, vid in enumerate(acting) if vid in collided],
            "fallback_slots": fallback,
        }
        if info["warmup"]:
            self._warmup_left -= 1
            if not self._warmup_left:  # step 0: the episode's scoring starts here
                self.metrics = EpisodeMetrics(self.config.step_length_s, demand_veh_h=self._demand)
                self._ever_deferred = {cast(str, self.holders[s]) for s in self._deferred_slots}
            info["truncated"] = info["episode_limit"] = False
            return reward, False, info
        self.steps += 1
        self.metrics.add_step(
            road_speeds, [r[FUEL] for r in raw.values()],
            [sensed[5] for sensed in self._sensed if sensed is not None], pairs, crossed, reward,
        )
        terminated = bool(pairs) and self.config.terminate_on_collision
        truncated = not terminated and self.steps >= self.episode_limit
        self.done = terminated or truncated
        info["truncated"] = info["episode_limit"] = truncated
        if self.done:
            info["episode"] = self._episode_record()
        return reward, terminated, info

    def _apply_actions(
        self, acting: Sequence[str | None], chosen: Sequence[int], fallback: Collection[int]
    ) -> list[float]:
        """Command each slot vehicle's speed for the next step; returns the speeds commanded
        (a vehicle SUMO drives is given its current speed)."""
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
                action = (fallback_action(self._rows.mask_rows[slot]) if slot in fallback
                          else chosen[slot])
                commanded[slot] = next_speed(speed, ACCELERATIONS_MPS2[action], dt, v_max)
                self._sim.command_speed(vid, commanded[slot])
            else:
                commanded[slot] = speed
        return commanded

    def _advance(
        self, acting: Sequence[str | None], fallback: Collection[int]
    ) -> tuple[list[tuple[str, str]], int]:
        """Run SUMO one step, hand back the vehicles that left, reassign the slots, detect
        collisions and observe; returns the step's collision pairs and crossed vehicles."""
        sumo_collisions = self._sim.step()
        if self._policy_driven and not self._masked_fallback:
            for slot in fallback:
                if acting[slot] in self._sim.raw:
                    self._sim.resume_control(cast(str, acting[slot]))
        pairs = [(c.collider, c.victim) for c in sumo_collisions]
        crossed = self._mark_left()
        self._assign_slots()
        pairs += self._distance_collisions({p for pair in pairs for p in pair})
        if pairs:
            self._assign_slots()
        self._observe()
        return pairs, crossed

    def _episode_record(self) -> dict[str, Any]:
        """The metrics record of the episode just ended (the queue left on the road included)."""
        queue = 0
        for vid, road_id, _ in self._sim.road_and_position():
            if road_id not in OUT_EDGES:
                queue += 1
                if vid not in self.metrics.time_loss_s:
                    self.metrics.time_loss_s[vid] = self._sim.time_loss(vid)
        self.metrics.queue_end_veh = queue
        self.metrics.deferred_vehicles = len(self._ever_deferred)
        self.metrics.backlog_end_veh = self._sim.pending_count()
        return self.metrics.summary()

    def get_obs(self) -> list[np.ndarray]:
        """Per-agent observations, each shape ``(obs_dim,)`` float32 (layout: msgs_schema): rows
        of one fresh copy (the environment's own arrays are never handed out)."""
        return list(self._rows.obs.copy())

    def get_obs_agent(self, agent_id: int) -> np.ndarray:
        return self._rows.obs[agent_id].copy()

    def get_obs_size(self) -> int:
        return self.obs_dim

    def get_state(self) -> np.ndarray:
        """Global state for the mixer: all observations concatenated, ``(n_agents * obs_dim,)``."""
        return self._rows.obs.reshape(-1).copy()

    def get_state_size(self) -> int:
        return self.n_agents * self.obs_dim

    def get_avail_actions(self) -> list[np.ndarray]:
        """Per-agent action masks, each shape ``(N_ACTIONS,)`` int8 (rule: cav_core.masks): rows of
        one fresh copy."""
        return list(self._rows.avail.copy())

    def get_avail_agent_actions(self, agent_id: int) -> np.ndarray:
        return self._rows.avail[agent_id].copy()

    def policy_slots(self) -> list[int]:
        """Occupied slots whose vehicle the policy drives now (under a road side: taken over;
        the others SUMO drives until the road side takes them)."""
        if not self._policy_driven:
            return []
        deferred = self._deferred_slots
        return [s for s, vid in enumerate(self.holders) if vid is not None and s not in deferred]

    def deferred_slots(self) -> list[int]:
        """Occupied slots whose vehicle SUMO still drives although the policy drives the CAVs
        (the road side could not take it over yet); ``[]`` when the policy drives nobody."""
        if not self._policy_driven:
            return []
        deferred = self._deferred_slots
        return [s for s, vid in enumerate(self.holders) if vid is not None and s in deferred]

    def paper_masks(self) -> np.ndarray:
        """The paper's masks of the slots now, ``(n_agents, N_ACTIONS)`` int8
        (:func:`cav_core.masks.paper_masks`): what a policy would choose under them, against what
        it chose under :meth:`get_avail_actions`, counts the road side's interventions."""
        speeds = [v[5] if v is not None else None for v in self._sensed]
        return paper_masks(self.spec, speeds, self.front_gaps_m)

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

    @property
    def zone_decision(self) -> ZoneDecision | None:
        """The zone rule's decision after the last step (``None`` under other road sides)."""
        return self.road_side.zone_decision

    def slot_state(self, slot: int) -> VehicleState | None:
        """State of the vehicle holding ``slot`` after the last step (``None``: empty slot)."""
        vid = self.holders[slot]
        return self._sim.slot_state(vid) if vid is not None else None

    @property
    def vehicle_ids(self) -> list[str]:
        """Vehicles on the road after the last step."""
        return list(self._sim.raw)

    def _mark_left(self) -> int:
        """Release slot vehicles that reached their exit edge; return how many vehicles crossed."""
        raw = self._sim.raw
        done = [vid for vid in self._controlled if vid not in raw or raw[vid][ROAD] in OUT_EDGES]
        crossed = 0
        for vid in done:
            self._controlled.pop(vid, None)
            self._driven.pop(vid, None)
            if vid in raw:  # reached its exit edge (the others collided and were removed)
                crossed += 1
                self.metrics.time_loss_s[vid] = self._sim.time_loss(vid)
                self.road_side.release(vid, SLOT_BY_LANE[self._sim.departed_lane[vid]])
        return crossed

    def _assign_slots(self) -> None:
        """Give each slot to the front-most vehicle of its incoming lane (largest distance from
        the lane's start) that has not reached its exit edge; take control of newcomers."""
        best_pos = [-math.inf] * self.n_agents
        holders: list[str | None] = [None] * self.n_agents
        departed_lane = self._sim.departed_lane
        offsets = self._sim.route_offset_m
        released = self.road_side.clearing
        wants_queue = self.road_side.wants_queue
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
            if wants_queue:
                queued.append((vid, slot, route_pos))
        if wants_queue:
            self.road_side.queue(queued, holders, best_pos)
        for vid in holders:
            if vid is not None and vid not in self._controlled:
                # Under a road side the policy drives a vehicle only once the road side takes
                # it over (in :meth:`_observe`); until then SUMO does.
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
        """Observations, masks, obstacle gaps and readings of the slots after a step, with the
        road side's decision on that state.

        Each slot's observation and mask are :func:`cav_core.observe.observe` of its reading and
        obstacle gap, computed by its per-step form :class:`~cav_core.observe.SlotObserver`."""
        sensed = self._sensed = self._sim.sense(self.holders)
        self._readings = None
        junction, deferred = self.road_side.decide(sensed, self._driven, self._controlled)
        self._ever_deferred.update(cast(str, self.holders[slot]) for slot in deferred)
        gaps = self.obstacle_gaps_m = list(self.front_gaps_m)
        if self._shielded and junction is not None:
            gaps = self.obstacle_gaps_m = [
                min(leader, line) for leader, line in zip(gaps, junction.obstacles, strict=True)
            ]
        self._deferred_slots = deferred
        self.junction = junction
        self._rows.fill(sensed, gaps, junction if self._v2x else None, deferred)

    @property
    def readings(self) -> list[OdomReading | None]:
        """Each slot's own odometry after the last step, as the bridge publishes it (stamp 0,
        SUMO's vehicle id; ``None``: empty slot). Built on first use after each step."""
        if self._readings is None:
            self._readings = [
                OdomReading(0, *v) if v is not None else None for v in self._sensed
            ]
        return self._readings

    @property
    def occupied(self) -> list[bool]:
        """Whether each slot holds a vehicle now."""
        return [vid is not None for vid in self.holders]
