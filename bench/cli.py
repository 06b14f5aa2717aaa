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
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cav-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="which", required=True)
    env = sub.add_parser("env", help="environment vs raw libsumo throughput")
    env.add_argument("--episodes", type=int, default=20)
    env.add_argument("--seed", type=int, default=0)
    env.add_argument("--density", type=float, default=150.0)
    ros = sub.add_parser("ros", help="lockstep ROS stack vs raw rclpy echo; real-time misses")
    ros.add_argument("--repeats", type=int, default=3)
    ros.add_argument("--episodes", type=int, default=2, help="stack episodes per repeat")
    ros.add_argument("--realtime-steps", type=int, default=2000, help="0 to skip")
    train = sub.add_parser("train", help="a short real cav-train run; projected budget time")
    train.add_argument("--steps", type=int, default=100_000, help="the measured run's budget")
    train.add_argument("--budget", type=int, default=1_500_000, help="the projected budget")
    train.add_argument("--workers", type=int, default=2, help="collectors")
    train.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                       help="collectors as Ray actors (local Ray, or the cluster at ADDRESS)")
    train.add_argument("--keep", type=Path, help="keep the measured run's folder here")
    train.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                       help="where the learner runs (cav-train --device)")
    train.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                       help="stop the measured run here if it has not finished (Ctrl-C's "
                            "resumable stop) and project from where it got")
    train.add_argument("--train-args", default="", metavar="FLAGS",
                       help="more cav-train flags for the measured run, one string (e.g. "
                            "\"--batch-size 64 --episodes-per-update 2\": another recipe)")
    collect = sub.add_parser("collect", help="collection scaling over collector counts")
    collect.add_argument("--workers", default="1,2", help="comma-separated collector counts")
    collect.add_argument("--episodes", type=int, default=6, help="episodes per collector")
    collect.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                         help="collectors as Ray actors (local Ray, or the cluster at ADDRESS)")
    args = parser.parse_args(argv)
    positive = {flag: getattr(args, flag[2:], 1)
                for flag in ("--episodes", "--repeats", "--steps", "--budget")}
    if args.which == "train":
        positive["--workers"] = args.workers
    bad = [f"{flag} {value}" for flag, value in positive.items() if value < 1]
    if args.which == "ros" and args.realtime_steps < 0:
        bad.append(f"--realtime-steps {args.realtime_steps}")
    if args.which == "env" and args.seed < 0:
        bad.append(f"--seed {args.seed}")
    if bad:
        parser.error(f"{', '.join(bad)}: must be >= 1 (--realtime-steps and --seed >= 0)")
    # Each benchmark is imported when chosen: ``ros`` loads rclpy, ``train`` and ``collect``
    # torch and the trainer, and none of them should pay for the others' imports.
    if args.which == "env":
        from bench.env import main_env  # (see above)

        main_env(args.episodes, args.seed, args.density)
    elif args.which == "ros":
        from bench.ros import main_ros  # (see above)

        main_ros(args.repeats, args.episodes, args.realtime_steps)
    elif args.which == "train":
        from bench.train import main_train  # (see above)

        main_train(steps=args.steps, budget=args.budget, workers=args.workers, ray=args.ray,
                   keep=args.keep, device=args.device, extra=tuple(shlex.split(args.train_args)),
                   time_limit_s=args.time_limit)
    elif args.which == "collect":
        from bench.train import main_collect  # (see above)

        counts = [int(n) for n in args.workers.split(",") if n.strip()]
        if not counts or min(counts) < 1:
            parser.error(f"--workers {args.workers!r}: comma-separated counts >= 1")
        main_collect(counts, args.episodes, args.ray)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
