#!/usr/bin/env python3
"""What any road side could reach from a warm start's state: the same 30 s of SUMO-driven
traffic at the real junction, then no conflicts at all.

Why: the warm protocol hands the road side the queues that SUMO's priority junction built during
the warm-up, and the ``overpass`` limit starts without them (its warm-up has no conflicts either).
This diagnostic separates the two losses. The warm-up runs at the real junction with SUMO's
drivers, as in ``cav-eval --set warmup_steps=300 --set warmup_driver=sumo``; from step 0 on the
road side is ``free`` (the zone road side with an empty table: it holds nobody) and SUMO's
junction collision check is off, so the slot vehicles drive ``accelerate``
through each other (collisions on the lanes are still detected). It is a bound, not a policy: the
scenario is generated into its own cache folder (``--cache``), never the one the project uses.

Usage: scripts/warm-state-bound.py [--density 300] [--episodes 100] [--seed 2000000] [--json F]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

import numpy as np

import sim_bridge.scenario as scenario
from cav_nodes.policies import AcceleratePolicy
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv


def _no_junction_collisions(cache: Path) -> None:
    """Generate scenarios into ``cache`` with SUMO's junction collision check off."""
    real_options = scenario.sumo_options

    def options(step_length_s: float, junction_type: str) -> dict[str, str]:
        chosen = real_options(step_length_s, junction_type)
        chosen["collision.check-junctions"] = "false"
        return chosen

    scenario.sumo_options = options
    scenario.default_cache_dir = lambda: cache


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--density", type=float, default=300.0)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=2_000_000)
    parser.add_argument("--warmup-steps", type=int, default=300)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/cav-warm-bound-scenarios"))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    _no_junction_collisions(args.cache)
    config = EnvConfig.from_kwargs(density=args.density, warmup_steps=args.warmup_steps,
                                   warmup_driver="sumo", road_side="free")
    env = IntersectionEnv(config)
    rule = AcceleratePolicy(0)
    speeds, crossed, collisions = [], [], 0
    try:
        for k in range(args.episodes):
            env.reset(seed=args.seed + k)
            done = False
            while not done:
                actions = [rule.act(np.zeros(0), m, None) for m in env.get_avail_actions()]
                _, terminated, info = env.step(actions)
                done = terminated or info["truncated"]
            record = info["episode"]
            speeds.append(record["avg_speed_mps"])
            crossed.append(record["crossed_vehicles"])
            collisions += record["collisions"]
            print(f"  episode {k + 1}/{args.episodes}: {speeds[-1]:.2f} m/s", file=sys.stderr)
    finally:
        env.close()
    half = 1.96 * statistics.stdev(speeds) / math.sqrt(len(speeds)) if len(speeds) > 1 else 0.0
    result = {
        "density": args.density, "seed": args.seed, "episodes": args.episodes,
        "avg_speed_mps": statistics.mean(speeds), "avg_speed_ci95": half,
        "crossed_vehicles": statistics.mean(crossed), "collisions": collisions,
    }
    print(json.dumps(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
