"""What caution buys the decentralised rule without a road side: ``v2v-fcfs`` at several stopping
margins.

Without a road side, the collisions of ``v2v-fcfs`` come from its blind spot
(:mod:`experiments.blind_spot`): a human who becomes a CAV when the slot vehicle ahead leaves may
already be unable to stop, and whoever it conflicts with must give way if it still can. A rule
that keeps a larger margin before its obstacles commits later, so it should be able to give way
more often, at a cost in speed. ``python -m experiments.rule_margin --margins 1,4,10 --episodes
200`` runs the rule at each margin (``road_side=none``, ``obs=v2v``, cold, development seeds
from 1000 by default: a sweep is tuning) at 150 and 300 veh/h/lane and prints, per cell, the
mean speed with its 95 % interval and the collisions in all; ``--out`` also writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cav_core.seeds import check_evaluation_seeds
from cav_nodes.policies import TeamPolicy
from cav_nodes.rules import V2vFcfsPolicy
from sim_bridge.stats import mean_ci95
from stack.run_setup import set_up_run
from training.rollout import run_episodes


def measure(margin_m: float, density: float, first_seed: int, episodes: int,
            overrides: dict[str, Any]) -> dict[str, Any]:
    """``episodes`` episodes of ``v2v-fcfs`` with stopping margin ``margin_m`` at ``density``:
    its speed (mean, 95 % half-width), its collisions per episode and in all."""
    torch.set_num_threads(1)
    setup = set_up_run("v2v-fcfs", density, {"road_side": "none", **overrides}, prog=None)
    team = TeamPolicy([V2vFcfsPolicy(slot, setup.spec, margin_m)
                       for slot in range(setup.spec.n_slots)])
    records = run_episodes(team, episodes, first_seed, setup.config)
    speed = mean_ci95([float(r["avg_speed_mps"]) for r in records])
    collisions = [float(r["collisions"]) for r in records]
    return {"margin_m": margin_m, "density": density, "episodes": episodes,
            "seeds": [first_seed, first_seed + episodes - 1],
            "speed_mps": {"mean": speed[0], "ci95": speed[1]},
            "collisions_per_episode": dict(zip(("mean", "ci95"), mean_ci95(collisions),
                                               strict=True)),
            "collisions": int(np.sum(collisions))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.rule_margin",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--margins", default="1,4,10", help="stopping margins, m (default 1,4,10)")
    parser.add_argument("--densities", default="150,300")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1000, help="first seed (development)")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    try:
        margins = [float(m) for m in args.margins.split(",")]
        densities = [float(d) for d in args.densities.split(",")]
        check_evaluation_seeds(args.seed, args.episodes)
    except ValueError as exc:
        print(f"rule_margin: {exc}", file=sys.stderr)
        return 2
    cells = []
    print("| margin m | density | speed m/s | collisions (episodes) |\n| --- | --- | --- | --- |")
    for density in densities:
        for margin in margins:
            cell = measure(margin, density, args.seed, args.episodes, {})
            cells.append(cell)
            print(f"| {margin:g} | {density:g} | {cell['speed_mps']['mean']:.2f} ± "
                  f"{cell['speed_mps']['ci95']:.2f} | {cell['collisions']} "
                  f"({args.episodes}) |", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"policy": "v2v-fcfs", "road_side": "none",
                                        "cells": cells}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
