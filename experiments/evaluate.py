"""``cav-eval``: run a policy for N seeded episodes, print the metrics table, write JSON and PNG.

Episode ``k`` uses seed ``S + k``, so two policies evaluated with the same ``--seed`` see the same
traffic (the same SUMO random streams) and their figures compare episode by episode. The default
``--seed`` is the first held-out seed (:data:`cav_core.seeds.REPORT_FIRST`); seeds that meet the
training stream are refused, and the tool says which stream its seeds are on
(:mod:`cav_core.seeds`). The JSON
holds every episode's record, the ``mean`` of each metric and ``ci95`` beside it (the half-width of
its 95 % confidence interval over the episodes).

Evaluation protocols (:data:`PROTOCOLS`):

- episodic, cold start (the default): the paper's 200 steps from time 0, one vehicle at rest per
  lane (``--set warmup_steps=0``);
- episodic, warm start: the same 200 steps after a 30 s warm-up (``--set warmup_steps=300``),
  driven by the policy under the road side being measured (``warmup_driver=policy``, the
  default; ``--set warmup_driver=sumo``: by SUMO's drivers at its priority junction, the
  earlier protocol); the protocol the comparison tables report;
- continuous: ``--duration SECONDS`` of traffic after a warm-up (60 s unless ``--set
  warmup_steps=K`` says otherwise), with the demand running to the end; the record's
  ``served_share`` (throughput against demand), ``mean_delay_s`` and ``queue_end_veh`` /
  ``backlog_end_veh`` (the queue left at the end) tell whether the junction keeps up.
``--ray [ADDRESS]`` fans the episodes out over ``--workers`` Ray tasks (a local Ray instance, or
an existing cluster) with the same records as one serial run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import torch

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_core.seeds import REPORT_FIRST, check_evaluation_seeds, stream_of
from cav_core.spec import CavSpec
from cav_nodes.policies import POLICIES, TeamPolicy, policy_needs, resolve_policy
from sim_bridge.config import EnvConfig, parse_overrides
from sim_bridge.metrics import METRIC_KEYS
from sim_bridge.report import (
    check_writable,
    ci95_record,
    format_table,
    mean_record,
    nanmean_rows,
    plot_series,
)
from stack.run_setup import set_up_run
from training.collect import check_ray_address, init_ray, seed_blocks
from training.rollout import run_episodes

REPORTED_KEYS: tuple[str, ...] = (
    *METRIC_KEYS, "avg_cav_speed_mps", "avg_moving_speed_mps", "episode_reward",
    "crossed_vehicles", "served_share", "queue_end_veh", "backlog_end_veh",
    "interventions_per_vehicle", "intervention_share",
)
"""Keys of the JSON's ``mean`` and ``ci95`` (those present in every record)."""


def _episodes_chunk(
    policy_name: str, epsilon: float, network_seed: int, spec: CavSpec, count: int,
    first_seed: int, config: EnvConfig, sumo_output_dir: Path | None,
) -> list[dict[str, Any]]:
    """Build the policy here (in a Ray worker) and run ``count`` episodes from ``first_seed``."""
    torch.set_num_threads(1)
    policy = TeamPolicy.build(policy_name, epsilon=epsilon, network_seed=network_seed, spec=spec)
    return run_episodes(policy, count, first_seed, config, sumo_output_dir)


def run_episodes_on_ray(
    policy_name: str, epsilon: float, network_seed: int, spec: CavSpec, episodes: int,
    seed: int, config: EnvConfig, workers: int, address: str = "",
    sumo_output_dir: Path | None = None,
) -> list[dict[str, Any]]:
    """:func:`run_episodes` fanned out over ``workers`` Ray tasks (``num_cpus=1`` each, one
    libsumo per worker process), on a local Ray instance or the cluster at ``address``.

    Each task builds the policy itself (a checkpoint folder must exist at the same path on every
    machine) and runs a contiguous block of seeds; every episode depends on its seed only, so
    the records equal those of one serial run (a test checks it).
    """
    import ray  # only with --ray: importing Ray costs a second

    owns = not ray.is_initialized()
    if owns:
        init_ray(address, workers)
    try:
        task = ray.remote(num_cpus=1)(_episodes_chunk)
        refs = [task.remote(policy_name, epsilon, network_seed, spec, count, first, config,
                            sumo_output_dir)
                for first, count in seed_blocks(seed, episodes, workers)]
        return [record for part in ray.get(refs) for record in part]
    finally:
        if owns:
            ray.shutdown()


def build_report(
    policy_name: str, config: EnvConfig, records: list[dict[str, Any]]
) -> dict[str, Any]:
    """The JSON document: config, per-episode records and the mean of the metrics."""
    numeric = [key for key in REPORTED_KEYS if all(key in r for r in records)]
    seeds = sorted(int(r["seed"]) for r in records)
    return {
        "policy": policy_name,
        "config": config.as_dict(),
        "seeds": [seeds[0], seeds[-1]],
        "seed_stream": stream_of(seeds[0], seeds[-1] - seeds[0] + 1),
        "episodes": records,
        "mean": mean_record(records, numeric),
        "ci95": ci95_record(records, numeric),
    }


PROTOCOLS: dict[str, dict[str, int]] = {
    "cold": {"warmup_steps": 0},
    "warm": {"warmup_steps": 300},
}
"""Episodic protocols: the overrides each one sets (the paper's 200 steps after them)."""
CONTINUOUS_WARMUP_STEPS = 600
"""Warm-up of the continuous protocol unless ``--set warmup_steps`` says otherwise (60 s)."""


def protocol_overrides(
    overrides: dict[str, Any], duration_s: float | None, step_length_s: float = 0.1
) -> dict[str, Any]:
    """The config overrides of a run: ``overrides`` as given, plus for the continuous protocol
    (``duration_s`` set) its step count, its warm-up (unless given) and a demand that lasts to
    the end (unless given)."""
    if duration_s is None:
        return dict(overrides)
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"--duration {duration_s} must be a number of seconds > 0")
    if "episode_steps" in overrides:
        raise ValueError("--duration sets episode_steps: give one or the other")
    out = dict(overrides)
    dt = out.get("step_length_s", step_length_s)
    out["episode_steps"] = max(1, round(duration_s / dt))
    out.setdefault("warmup_steps", CONTINUOUS_WARMUP_STEPS)
    out.setdefault(
        "demand_duration_s", max(3600.0, (out["warmup_steps"] + out["episode_steps"] + 1) * dt)
    )
    return out


def evaluate_policy(policy: str, density: float, overrides: dict[str, Any], first_seed: int,
                    episodes: int) -> dict[str, Any]:
    """``episodes`` greedy episodes of ``policy`` (a name or a checkpoint folder): per-episode
    records without their series, and the mean speed and fuel series over the episodes."""
    torch.set_num_threads(1)
    run = set_up_run(policy, density, overrides)
    records = run_episodes(run.team, episodes, first_seed, run.config)
    series = {key: [None if math.isnan(v) else float(v) for v in
                    nanmean_rows([r.pop(key) for r in records])]
              for key in ("speed_series", "fuel_series")}
    return {"policy": run.policy, "config": run.config.as_dict(), "episodes": records, **series}


def stale_reason(policy: str, config: dict[str, Any]) -> str | None:
    """Why a stored evaluation of ``policy`` (its nested ``config``, as :func:`build_report`
    writes it) no longer measures that policy, or ``None``: a stored driver or a field the policy
    fixes that differs from what it runs with now (an ``overpass`` run from before the limit
    became policy-driven, say). Cached and reused results are checked with it."""
    density = config.get("scenario", {}).get("density_veh_h_lane")
    needs = policy_needs(resolve_policy(policy, density))
    wanted: dict[str, object] = {"cav_driver": needs.cav_driver, **needs.scenario_overrides}
    for key, value in wanted.items():
        stored = config.get(key, config.get("scenario", {}).get(key))
        if stored != value:
            return f"it ran with {key}={stored!r}, the policy now runs with {key}={value!r}"
    return None


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``cav-eval``."""
    parser = argparse.ArgumentParser(prog="cav-eval", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy", default="keep",
        help=f"one of {', '.join(POLICIES)}, or a checkpoint folder (default: %(default)s)"
    )
    parser.add_argument("--epsilon", type=float, default=0.0,
                        help="exploration (network policies; default: %(default)g)")
    parser.add_argument("--network-seed", type=int, default=0,
                        help="weights of 'untrained' (default: %(default)s)")
    parser.add_argument("--density", type=float, default=DEFAULT_DENSITY_VEH_H_LANE,
                        help="veh/h/lane (default: %(default)g)")
    parser.add_argument("--episodes", type=int, default=5,
                        help="episodes, seeds --seed onwards (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=REPORT_FIRST,
                        help="seed of the first episode (default: the first held-out seed, "
                             f"{REPORT_FIRST:,}; see cav_core.seeds)")
    parser.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                        help="continuous protocol: SECONDS of traffic per episode after a "
                             f"{CONTINUOUS_WARMUP_STEPS // 10} s warm-up (see the module doc; "
                             "default: none, the episodic protocol)")
    parser.add_argument("--sumo-output", type=Path,
                        help="folder for SUMO's XML outputs (default: none written)")
    parser.add_argument("--json", type=Path,
                        help="write the per-episode records and mean here (default: none)")
    parser.add_argument("--plot", type=Path,
                        help="write a PNG of speed and fuel over time here (default: none)")
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help="fan the episodes out over Ray tasks: on a local Ray instance, or "
                             "on the cluster at ADDRESS (HEAD:6379 or auto; default: no Ray, "
                             "one process)")
    parser.add_argument("--workers", type=int, default=2,
                        help="parallel Ray tasks with --ray (default: %(default)s)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="any other environment config field (repeatable; default: none), e.g. --set "
             "episode_steps=400",
    )
    return parser


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)  # one thread per process (a network of 64 units gains nothing more)
    try:
        if args.episodes < 1 or args.seed < 0 or args.workers < 1:
            raise ValueError(f"--episodes {args.episodes} and --workers {args.workers} must be "
                             f">= 1 and --seed {args.seed} >= 0")
        stream = check_evaluation_seeds(args.seed, args.episodes)
        for flag, path in (("--json", args.json), ("--plot", args.plot)):
            if path is not None:
                check_writable(path, flag)
        if args.sumo_output is not None:
            check_writable(args.sumo_output, "--sumo-output", folder=True)
        if args.ray is not None:
            check_ray_address(args.ray)
        requested = parse_overrides(args.set)
        overrides = protocol_overrides(requested, args.duration)
        run = set_up_run(args.policy, args.density, overrides, requested,
                         epsilon=args.epsilon, network_seed=args.network_seed)
    except ValueError as exc:  # CheckpointError and SpecError included: the file and the field
        print(f"cav-eval: {exc}", file=sys.stderr)
        return 2
    args.policy, config, policy = run.policy, run.config, run.team  # default: the density's own
    if run.choice is not None:
        print(f"cav-eval: {run.choice}", file=sys.stderr)
    print(
        f"evaluating policy '{policy.name}' at {args.density:g} veh/h/lane, "
        f"{args.episodes} episodes from seed {args.seed} ({stream} seeds"
        f"{', held out' if stream == 'report' else ', not held out'})",
        file=sys.stderr,
    )
    if args.ray is None:
        records = run_episodes(
            policy, args.episodes, args.seed, config, args.sumo_output, progress=True
        )
    else:
        records = run_episodes_on_ray(
            args.policy, args.epsilon, args.network_seed, run.load_spec, args.episodes,
            args.seed, config, args.workers, args.ray, args.sumo_output,
        )
    print(format_table(records, title=f"policy={policy.name} density={args.density:g}"))
    report = build_report(policy.name, config, records)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1, allow_nan=False))
        print(f"wrote {args.json}", file=sys.stderr)
    if args.plot:
        plot_series({policy.name: records}, config.step_length_s, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
