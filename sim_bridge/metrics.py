"""Episode metrics, accumulated step by step from plain values (no SUMO calls here).

- ``avg_speed_mps``: the paper's average speed: per step, the mean speed of all vehicles on the
  road (CAVs and humans), averaged over the steps that had at least one vehicle (empty-road time
  is left out, as the paper wipes out its zero-speed stretches).
- ``avg_cav_speed_mps``: the same over the vehicles holding agent slots only.
- ``avg_moving_speed_mps``: the other reading of the paper's "wiping out the zero-speed
  duration": per step, the mean speed of the vehicles that move (faster than SUMO's halting
  speed, :data:`MOVING_SPEED_MPS`), averaged over the steps where any does; stopped vehicles
  are left out as well as empty-road time. Always at least ``avg_speed_mps``' per-step value.
- ``avg_fuel_ml_s``: per step, the mean fuel rate (ml/s, SUMO's volumetric fuel) of the vehicles
  on the road, averaged over non-empty steps.
- ``collisions``: collision events in the episode (one per pair of vehicles involved);
  ``collided_vehicles``: distinct vehicles involved.
- ``throughput_veh_h``: vehicles that left the junction during the episode, per hour of episode.
- ``mean_delay_s``: delay at the intersection: SUMO's ``timeLoss`` (time lost against driving at
  the desired speed) of each vehicle when it left the junction, or at the episode's end for the
  vehicles still approaching or crossing it; collided vehicles are left out.
- ``demand_veh_h``: the traffic demanded, all incoming lanes together (flows only, not the
  vehicles placed at time 0); ``served_share``: ``throughput_veh_h / demand_veh_h``, the
  continuous protocol's test that the queue does not grow (1 when demand is 0).
- ``queue_end_veh``: vehicles on the approaches or in the junction at the episode's end (not yet
  crossed); ``backlog_end_veh``: vehicles due to enter but held back by SUMO because their
  lane's entry was still occupied (a queue that has grown past the arm's end).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

METRIC_KEYS: tuple[str, ...] = (
    "avg_speed_mps",
    "avg_fuel_ml_s",
    "collisions",
    "throughput_veh_h",
    "mean_delay_s",
)
"""Headline metrics, in table order (the keys outside checks rely on)."""


MOVING_SPEED_MPS = 0.1
"""SUMO's halting speed: a vehicle slower than this counts as stopped (``avg_moving_speed_mps``)."""


def mean_or_nan(values: Iterable[float]) -> float:
    """Mean of ``values``, NaN when there are none (plain Python: called every step)."""
    total, count = 0.0, 0
    for value in values:
        total += value
        count += 1
    return total / count if count else math.nan


@dataclass
class EpisodeMetrics:
    """Accumulator of one episode's metrics; call :meth:`add_step` once per step."""

    step_length_s: float
    speed_series: list[float] = field(default_factory=list)
    """Mean speed of vehicles on the road per step (NaN when the road is empty)."""
    fuel_series: list[float] = field(default_factory=list)
    """Mean fuel rate (ml/s) of vehicles on the road per step (NaN when empty)."""
    cav_speed_series: list[float] = field(default_factory=list)
    moving_speed_series: list[float] = field(default_factory=list)
    """Mean speed of the moving vehicles per step (NaN when none moves)."""
    collisions: int = 0
    collided_vehicles: set[str] = field(default_factory=set)
    crossed: int = 0
    reward_sum: float = 0.0
    time_loss_s: dict[str, float] = field(default_factory=dict)
    """Delay of each vehicle (filled by the environment; see the module docstring)."""
    demand_veh_h: float = 0.0
    """Demand of all incoming lanes together (set by the environment)."""
    queue_end_veh: int = 0
    """Vehicles not yet crossed at the episode's end (set by the environment)."""
    backlog_end_veh: int = 0
    """Vehicles waiting to be inserted at the episode's end (set by the environment)."""
    deferred_vehicles: int = 0
    """Slot vehicles SUMO kept driving for a while because the road side could not yet keep them
    safe (:mod:`cav_core.takeover`; set by the environment)."""

    def add_step(
        self,
        speeds_mps: Iterable[float],
        fuel_ml_s: Iterable[float],
        cav_speeds_mps: Iterable[float],
        collision_pairs: Iterable[tuple[str, str]],
        crossed: int,
        reward: float,
    ) -> None:
        """Record one step: values of the vehicles on the road after the step."""
        speeds_mps = list(speeds_mps)
        self.speed_series.append(mean_or_nan(speeds_mps))
        self.moving_speed_series.append(
            mean_or_nan(v for v in speeds_mps if v > MOVING_SPEED_MPS))
        self.fuel_series.append(mean_or_nan(fuel_ml_s))
        self.cav_speed_series.append(mean_or_nan(cav_speeds_mps))
        for pair in collision_pairs:
            self.collisions += 1
            self.collided_vehicles.update(pair)
        self.crossed += crossed
        self.reward_sum += reward

    @staticmethod
    def _mean_non_empty(series: list[float]) -> float:
        values = np.asarray(series, dtype=float)
        values = values[~np.isnan(values)]
        return float(values.mean()) if values.size else 0.0

    def summary(self) -> dict[str, float | int]:
        """The episode's record: headline metrics plus a few diagnostics."""
        duration_s = len(self.speed_series) * self.step_length_s
        delays = list(self.time_loss_s.values())
        throughput = self.crossed * 3600.0 / duration_s if duration_s else 0.0
        return {
            "avg_speed_mps": self._mean_non_empty(self.speed_series),
            "avg_fuel_ml_s": self._mean_non_empty(self.fuel_series),
            "collisions": self.collisions,
            "throughput_veh_h": throughput,
            "mean_delay_s": float(np.mean(delays)) if delays else 0.0,
            "avg_cav_speed_mps": self._mean_non_empty(self.cav_speed_series),
            "avg_moving_speed_mps": self._mean_non_empty(self.moving_speed_series),
            "collided_vehicles": len(self.collided_vehicles),
            "crossed_vehicles": self.crossed,
            "episode_reward": self.reward_sum,
            "steps": len(self.speed_series),
            "demand_veh_h": self.demand_veh_h,
            "served_share": throughput / self.demand_veh_h if self.demand_veh_h else 1.0,
            "queue_end_veh": self.queue_end_veh,
            "backlog_end_veh": self.backlog_end_veh,
            "deferred_vehicles": self.deferred_vehicles,
        }
