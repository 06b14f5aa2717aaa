"""``cav-bench``: benchmarks that print ratios against a baseline measured in the same run.

``cav-bench env``: environment steps/s with 8 agents against raw libsumo on the same scenario
files; ``cav-bench ros``: the lockstep ROS stack against a raw rclpy echo baseline, plus the
real-time mode's deadline misses. The last line of each reads ``ratio=<float>``.
``cav-bench train``: steps/s and updates/s, and the projected time of the 1.5 M-step budget;
its last line reads ``projected_minutes=<float>``.
"""

from __future__ import annotations

import argparse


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
    train = sub.add_parser("train", help="env steps/s, updates/s, projected budget time")
    train.add_argument("--steps", type=int, default=1_500_000)
    args = parser.parse_args(argv)
    if args.which == "env":
        from training.bench_env import main_env

        main_env(args.episodes, args.seed, args.density)
    elif args.which == "ros":
        from training.bench_ros import main_ros

        main_ros(args.repeats, args.episodes, args.realtime_steps)
    elif args.which == "train":
        from training.bench_train import main_train

        main_train(steps=args.steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
