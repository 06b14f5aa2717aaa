"""``cav-bench``: benchmarks that print ratios against a baseline measured in the same run.

``cav-bench env``: environment steps/s with 8 agents against raw libsumo on the same scenario
files; the last line reads ``ratio=<float>``.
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
    args = parser.parse_args(argv)
    if args.which == "env":
        from training.bench_env import main_env

        main_env(args.episodes, args.seed, args.density)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
