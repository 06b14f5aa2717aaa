"""``cav-round``: one round of the loop that ties the ROS stack and the trainer.

1. collect: ``cav-launch`` runs the stack with epsilon-greedy CAV nodes on ``--policy`` (a
   checkpoint folder, or ``untrained`` for the first round) and records a bag into ``--bags``;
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
from training.config import TrainConfig
from training.train import train


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cav-round", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="untrained", help="checkpoint folder or untrained")
    parser.add_argument("--bags", type=Path, required=True, help="folder of this loop's bags")
    parser.add_argument("--out", type=Path, required=True, help="run folder of the training")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--epsilon", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=0,
                        help="the loop's seed: the collection's first episode seed is drawn from "
                             "the training stream with it and the round's index (cav_core.seeds)")
    parser.add_argument("--steps", type=int, default=20_000, help="training data budget")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--variant", default="qmix")
    parser.add_argument("--domain-id", type=int)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="environment override, for the collection and the training alike")
    args = parser.parse_args(argv)
    try:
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
              "--seed", str(first_seed), "--record", str(bag),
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
