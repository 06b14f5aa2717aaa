"""``cav-bench``: benchmarks that print ratios against a baseline measured in the same run.

``cav-bench env``: environment steps/s with 8 agents against raw libsumo on the same scenario
files; ``cav-bench ros``: the lockstep ROS stack against a raw rclpy echo baseline, plus the
real-time mode's deadline misses. The last line of each reads ``ratio=<float>``.
``cav-bench train``: the learner's updates/s (fused recurrence against the ``GRUCell`` loop), a
real ``cav-train`` run of a short budget timed end to end, and the 1.5 M-step budget projected
from its measured rate; its last line reads ``projected_minutes=<float>``.
``cav-bench collect``: collection steps/s with 1, 2, ... collectors (local processes or Ray
actors) and how many collectors the learner can feed; its last line reads ``ratio=<float>``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE


def build_parser() -> argparse.ArgumentParser:
    """``cav-bench``'s parser and its subcommands' (each option's help names its default)."""
    parser = argparse.ArgumentParser(prog="cav-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="which", required=True)
    env = sub.add_parser("env", help="environment vs raw libsumo throughput",
                         description="Environment steps/s with 8 agents against raw libsumo.")
    env.add_argument("--episodes", type=int, default=20,
                     help="episodes of each side (default: %(default)s)")
    env.add_argument("--seed", type=int, default=0,
                     help="the first episode's seed (default: %(default)s)")
    env.add_argument("--density", default=f"{DEFAULT_DENSITY_VEH_H_LANE:g},300",
                     help="arrivals, veh/h/lane, one or a comma-separated list measured in the "
                          "same run (default: %(default)s)")
    ros = sub.add_parser("ros", help="lockstep ROS stack vs raw rclpy echo; real-time misses",
                         description="The lockstep ROS stack against a raw rclpy echo "
                                     "baseline, and the real-time mode's deadline misses.")
    ros.add_argument("--repeats", type=int, default=3,
                     help="interleaved repeats of each side (default: %(default)s)")
    ros.add_argument("--episodes", type=int, default=2,
                     help="stack episodes per repeat (default: %(default)s)")
    ros.add_argument("--realtime-steps", type=int, default=2000,
                     help="steps of the real-time run, 0 to skip (default: %(default)s)")
    train = sub.add_parser("train", help="a short real cav-train run; projected budget time",
                           description="The learner's updates/s and a short real cav-train "
                                       "run, timed; the budget projected from its rate.")
    train.add_argument("--steps", type=int, default=100_000,
                       help="the measured run's budget (default: %(default)s)")
    train.add_argument("--budget", type=int, default=1_500_000,
                       help="the projected budget (default: %(default)s)")
    train.add_argument("--workers", type=int, default=2, help="collectors (default: %(default)s)")
    train.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                       help="collectors as Ray actors (local Ray, or the cluster at ADDRESS; "
                            "default: local processes)")
    train.add_argument("--keep", type=Path,
                       help="keep the measured run's folder here (default: a temporary one)")
    train.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                       help="where the learner runs (cav-train --device; default: %(default)s)")
    train.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                       help="stop the measured run here if it has not finished (Ctrl-C's "
                            "resumable stop) and project from where it got (default: none)")
    train.add_argument("--train-args", default="", metavar="FLAGS",
                       help="more cav-train flags for the measured run, one string (e.g. "
                            "\"--batch-size 64 --episodes-per-update 2\": another recipe; "
                            "default: none)")
    collect = sub.add_parser("collect", help="collection scaling over collector counts",
                             description="Collection steps/s with 1, 2, ... collectors.")
    collect.add_argument("--workers", default="1,2",
                         help="comma-separated collector counts (default: %(default)s)")
    collect.add_argument("--episodes", type=int, default=6,
                         help="episodes per collector (default: %(default)s)")
    collect.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                         help="collectors as Ray actors (local Ray, or the cluster at ADDRESS; "
                              "default: local processes)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    positive = {flag: getattr(args, flag[2:], 1)
                for flag in ("--episodes", "--repeats", "--steps", "--budget")}
    if args.which == "train":
        positive["--workers"] = args.workers
    bad = [f"{flag} {value}" for flag, value in positive.items() if value < 1]
    if args.which == "ros" and args.realtime_steps < 0:
        bad.append(f"--realtime-steps {args.realtime_steps}")
    densities: list[float] = []
    if args.which == "env":
        if args.seed < 0:
            bad.append(f"--seed {args.seed}")
        try:
            densities = [float(d) for d in args.density.split(",") if d.strip()]
        except ValueError:
            densities = []
        if not densities or not all(d > 0 for d in densities):
            parser.error(f"--density {args.density!r}: one or more comma-separated numbers > 0")
    if bad:
        parser.error(f"{', '.join(bad)}: must be >= 1 (--realtime-steps and --seed >= 0)")
    # Each benchmark is imported when chosen: ``ros`` loads rclpy, ``train`` and ``collect``
    # torch and the trainer, and none of them should pay for the others' imports.
    if args.which == "env":
        from bench.env import main_env  # (see above)

        main_env(args.episodes, args.seed, densities)
    elif args.which == "ros":
        from bench.ros import main_ros  # (see above)

        main_ros(args.repeats, args.episodes, args.realtime_steps)
    elif args.which == "train":
        try:
            extra = _check_train(args)
        except ValueError as exc:
            print(f"cav-bench: {exc}", file=sys.stderr)
            return 2
        from bench.train import main_train  # (see above)

        main_train(steps=args.steps, budget=args.budget, workers=args.workers, ray=args.ray,
                   keep=args.keep, device=args.device, extra=extra,
                   time_limit_s=args.time_limit)
    elif args.which == "collect":
        counts = [n.strip() for n in args.workers.split(",") if n.strip()]
        if not counts or not all(n.isdigit() and int(n) >= 1 for n in counts):
            parser.error(f"--workers {args.workers!r}: comma-separated counts >= 1")
        from training.collect import check_ray_address  # (see above)

        try:
            if args.ray is not None:
                check_ray_address(args.ray)
        except ValueError as exc:
            print(f"cav-bench: {exc}", file=sys.stderr)
            return 2
        from bench.train import main_collect  # (see above)

        main_collect([int(n) for n in counts], args.episodes, args.ray)
    return 0


def _check_train(args: argparse.Namespace) -> tuple[str, ...]:
    """``cav-bench train``'s inputs, checked before the learner's benchmark runs (``ValueError``
    naming the flag): the device, ``--keep``'s place, ``--time-limit``, the Ray head and the
    measured run's ``cav-train`` flags (``--train-args``, returned split)."""
    # Here, not at the top: torch and the trainer (see main).
    from sim_bridge.report import check_writable  # (see above)
    from training.collect import check_ray_address  # (see above)
    from training.config import parse_args  # (see above)
    from training.device import resolve_device  # (see above)

    resolve_device(args.device)
    if args.time_limit is not None and not args.time_limit > 0:
        raise ValueError(f"--time-limit {args.time_limit} must be > 0")
    if args.keep is not None:
        check_writable(args.keep, "--keep", folder=True)
    if args.ray is not None:
        check_ray_address(args.ray)
    try:
        extra = tuple(shlex.split(args.train_args))
    except ValueError as exc:
        raise ValueError(f"--train-args {args.train_args!r}: {exc}") from None
    try:
        parse_args(["--steps", str(args.steps), "--workers", str(args.workers),
                    "--device", args.device, *extra])
    except ValueError as exc:
        raise ValueError(f"--train-args {args.train_args!r}: {exc}") from None
    return extra


if __name__ == "__main__":
    raise SystemExit(main())
