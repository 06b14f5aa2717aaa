"""The blind spot of V2V without a road side: humans who become CAVs already committed.

Without a road side nobody caps the humans behind the slot vehicles, and the ``v2v``
observation hears only the CAVs. When a slot vehicle reaches its exit edge, the human behind it
becomes the slot's CAV; if it is by then unable to stop before its hold point (its earliest
conflict zone, or the stop line), no CAV heard of it before it was committed, and whoever it
conflicts with must give way, if it still can.

``python -m experiments.blind_spot --policy v2v-fcfs --density 300 --episodes 100`` drives the
policy (``road_side=none``, ``obs=v2v``, cold) and counts per episode: the new CAVs (a vehicle
taking a slot after step 0), the ones committed on arrival, the collisions, and the collisions
where one of the two vehicles was committed on arrival. That last share says how much of a
policy's collision rate is the blind spot's, which no policy of this observation can see
coming. Development seeds by default (1000 on); any seeds but the training stream's (a count
tunes nothing, so it may run on the held-out episodes of a table, to explain that table's
collisions).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_core.masks import stopping_slack_m
from cav_core.seeds import check_evaluation_seeds
from cav_core.v2v_rule import STOP_MARGIN_M, read_v2v
from cav_nodes.policies import TeamPolicy
from sim_bridge.config import EnvConfig, parse_overrides
from sim_bridge.env import IntersectionEnv
from sim_bridge.stats import mean_ci95
from training.rollout import start_episode


def committed(u_m: float, speed_mps: float, hold_point_m: float, dt_s: float,
              margin_m: float = STOP_MARGIN_M) -> bool:
    """Whether a vehicle at arc ``u_m`` and ``speed_mps`` can no longer stop short of
    ``hold_point_m`` by ``margin_m``, braking fully from the next step: the stopping rule's reach
    (one step at its speed, then :func:`cav_core.masks.stopping_slack_m`), which is what
    ``v2v-fcfs`` acts on. Stricter than the observation's committed flag
    (:func:`cav_core.v2v.committed`: braking from now, no margin), which is the zone rule's
    order, not whether a yield still works."""
    return stopping_slack_m(hold_point_m - u_m - speed_mps * dt_s - margin_m, speed_mps) < 0.0


def episode_counts(env: IntersectionEnv, policy: TeamPolicy, seed: int) -> dict[str, int]:
    """One episode of ``policy``: new CAVs (a vehicle taking a slot after step 0: the human
    behind one that left, or the first of an empty lane), those committed on arrival,
    collisions, and collisions involving one of those."""
    spec = env.spec
    assert spec.junction_map is not None  # obs=v2v
    hold = spec.junction_map.table.hold_point_m
    start_episode(env, policy, seed)
    previous = list(env.holders)
    late: set[str] = set()
    counts = {"new_cavs": 0, "committed_on_arrival": 0, "collisions": 0,
              "collisions_of_committed": 0}
    done = False
    while not done:
        obs = env.get_obs()
        holders = list(env.holders)
        for slot, vid in enumerate(holders):
            if vid is None or vid == previous[slot]:
                continue  # empty, or the same vehicle
            counts["new_cavs"] += 1
            own = read_v2v(obs[slot], slot, spec)[slot]
            if own is not None and committed(own.u_m, own.speed_mps, hold[slot],
                                             spec.step_length_s):
                counts["committed_on_arrival"] += 1
                late.add(vid)
        previous = holders
        _, terminated, info = env.step(policy.act(obs, env.get_avail_actions(), holders))
        counts["collisions"] += info["collisions"]
        if info["collisions"] and any(holders[s] in late for s in info["collided_slots"]):
            counts["collisions_of_committed"] += 1
        done = terminated or info["truncated"]
    return counts


def measure(policy_name: str, density: float, episodes: int, first_seed: int,
            overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every episode's counts and their means with 95 % intervals, in the V2V scenario with no
    road side and the scenario ``overrides`` (``EnvConfig`` fields, e.g. ``initial_speed``)."""
    fields = {**(overrides or {}), "density": density, "obs": "v2v", "road_side": "none"}
    config = EnvConfig.from_kwargs(**fields)
    env = IntersectionEnv(config)
    try:
        policy = TeamPolicy.build(policy_name, spec=env.spec)
        rows = [episode_counts(env, policy, first_seed + k) for k in range(episodes)]
    finally:
        env.close()
    summary = {key: mean_ci95([r[key] for r in rows]) for key in rows[0]}
    total = {key: int(np.sum([r[key] for r in rows])) for key in rows[0]}
    return {"policy": policy_name, "density": density, "episodes": episodes,
            "first_seed": first_seed, "overrides": dict(overrides or {}), "totals": total,
            "per_episode": {k: {"mean": m, "ci95": c} for k, (m, c) in summary.items()},
            "episodes_counts": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.blind_spot",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="v2v-fcfs")
    parser.add_argument("--density", type=float, default=DEFAULT_DENSITY_VEH_H_LANE)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1000,
                        help="first seed (default 1000: development)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a scenario field (e.g. initial_speed=random); repeatable; the "
                             "observation and road side stay v2v and none")
    parser.add_argument("--out", default="", help="also write the JSON here")
    args = parser.parse_args(argv)
    try:
        check_evaluation_seeds(args.seed, args.episodes)
        overrides = parse_overrides(args.set)
        fixed = sorted(set(overrides) & {"density", "obs", "road_side"})
        if fixed:
            raise ValueError(f"--set {', '.join(fixed)}: fixed here (use --density; the blind "
                             "spot is V2V's without a road side)")
        EnvConfig.from_kwargs(**{**overrides, "density": args.density})  # refused before SUMO
    except ValueError as exc:
        print(f"blind_spot: {exc}", file=sys.stderr)
        return 2
    result = measure(args.policy, args.density, args.episodes, args.seed, overrides)
    text = json.dumps({k: v for k, v in result.items() if k != "episodes_counts"}, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as handle:
            json.dump(result, handle, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
