"""``cav-round``: one round of the loop that ties the ROS stack and the trainer.

1. collect: ``cav-launch`` runs the stack with epsilon-greedy CAV nodes on ``--policy`` (a
   checkpoint folder, or ``untrained`` for the first round) and records a bag into ``--bags``,
   on training-stream seeds (``cav-launch --training-collection``: the launcher refuses them
   to any other run);
2. train: ``cav-train --source bags`` on every bag under ``--bags`` (all rounds so far), warm-
   started from the policy's checkpoint if it is one;
3. hand over: the new checkpoint is ``<out>/checkpoints/last``, printed on the last line, ready
   for the next round's ``--policy``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from cav_core.seeds import training_seed
from sim_bridge.config import parse_overrides
from sim_bridge.report import check_writable
from training.config import TrainConfig
from training.train import train


def build_parser() -> argparse.ArgumentParser:
    """``cav-round``'s parser (each option's help names its default)."""
    parser = argparse.ArgumentParser(prog="cav-round", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="untrained",
                        help="the collection's policy: a checkpoint folder (the training warm-"
                             "starts from it) or untrained (default: %(default)s)")
    parser.add_argument("--bags", type=Path, required=True,
                        help="folder of this loop's bags: the round records one more into it "
                             "and trains on all of them (required)")
    parser.add_argument("--out", type=Path, required=True,
                        help="run folder of the training, replaced each round (required)")
    parser.add_argument("--episodes", type=int, default=2,
                        help="episodes the stack collects (default: %(default)s)")
    parser.add_argument("--epsilon", type=float, default=0.2,
                        help="the CAV nodes' exploration during the collection "
                             "(default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="the loop's seed: the collection's first episode seed is drawn from "
                             "the training stream with it and the round's index (cav_core.seeds; "
                             "default: %(default)s)")
    parser.add_argument("--steps", type=int, default=20_000,
                        help="training data budget (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=32,
                        help="episodes per update (default: %(default)s)")
    parser.add_argument("--variant", default="qmix",
                        help="the method (a value method: they learn from bags; "
                             "default: %(default)s)")
    parser.add_argument("--domain-id", type=int,
                        help="ROS_DOMAIN_ID of the collection (default: cav-launch's, derived)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="environment override, for the collection and the training alike, "
                             "repeatable (default: none)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        # Before the collection (minutes): a place where the round cannot write stops it now.
        check_writable(args.bags, "--bags", folder=True)
        check_writable(args.out, "--out", folder=True)
        overrides = parse_overrides(args.set)
        config = TrainConfig(source="bags", bags=str(args.bags), steps=args.steps,
                             batch_size=args.batch_size, variant=args.variant, out=str(args.out),
                             seed=args.seed, env=overrides,
                             warm_start=args.policy if Path(args.policy).is_dir() else "",
                             overwrite=True)
    except ValueError as exc:
        print(f"cav-round: {exc}", file=sys.stderr)
        return 2
    round_index = len(list(args.bags.glob("round-*"))) if args.bags.is_dir() else 0
    first_seed = training_seed(args.seed, round_index)
    bag = args.bags / f"round-{time.strftime('%Y%m%d-%H%M%S')}-seed{first_seed}"
    launch = [sys.executable, "-m", "stack.launch", "--policy", args.policy,
              "--epsilon", str(args.epsilon), "--episodes", str(args.episodes),
              "--seed", str(first_seed), "--record", str(bag), "--training-collection",
              "--run-dir", str(args.bags / "logs" / bag.name)]
    if args.domain_id is not None:
        launch += ["--domain-id", str(args.domain_id)]
    for pair in args.set:
        launch += ["--set", pair]
    print(f"[round] collecting {args.episodes} episode(s) into {bag}", file=sys.stderr)
    if subprocess.run(launch).returncode != 0:
        print("[round] collection failed", file=sys.stderr)
        return 1
    # The bags carry their spec and configuration: a contradicting --set is an error.
    code = train(config)
    if code != 0:
        return code
    print(args.out / "checkpoints" / "last")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
