"""``cav-round``: one round of the loop that ties the ROS stack and the trainer.

1. collect: ``cav-launch`` runs the stack with epsilon-greedy CAV nodes on ``--policy`` (a
   checkpoint folder, or ``untrained`` for the first round) and records a bag into ``--bags``;
2. train: ``cav-train --source bags`` on every bag under ``--bags`` (all rounds so far), resuming
   from the policy's checkpoint if it is one;
3. hand over: the new checkpoint is ``<out>/checkpoints/last``, printed on the last line, ready
   for the next round's ``--policy``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from training.train import main as train_main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cav-round", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="untrained", help="checkpoint folder or untrained")
    parser.add_argument("--bags", type=Path, required=True, help="folder of this loop's bags")
    parser.add_argument("--out", type=Path, required=True, help="run folder of the training")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--epsilon", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20_000, help="training data budget")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--variant", default="qmix")
    parser.add_argument("--domain-id", type=int)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="environment override, for the collection and the training alike")
    args = parser.parse_args(argv)
    bag = args.bags / f"round-{time.strftime('%Y%m%d-%H%M%S')}-seed{args.seed}"
    launch = [sys.executable, "-m", "stack.launch", "--policy", args.policy,
              "--epsilon", str(args.epsilon), "--episodes", str(args.episodes),
              "--seed", str(args.seed), "--record", str(bag),
              "--run-dir", str(args.bags / "logs" / bag.name)]
    if args.domain_id is not None:
        launch += ["--domain-id", str(args.domain_id)]
    for pair in args.set:
        launch += ["--set", pair]
    print(f"[round] collecting {args.episodes} episode(s) into {bag}", file=sys.stderr)
    if subprocess.run(launch).returncode != 0:
        print("[round] collection failed", file=sys.stderr)
        return 1
    train_args = ["--source", "bags", "--bags", str(args.bags), "--steps", str(args.steps),
                  "--batch-size", str(args.batch_size), "--variant", args.variant,
                  "--out", str(args.out), "--seed", str(args.seed)]
    for pair in args.set:  # the bags carry their spec: a contradicting --set is an error
        train_args += ["--set", pair]
    if Path(args.policy).is_dir():
        train_args += ["--resume", args.policy]
    code = train_main(train_args)
    if code != 0:
        return code
    print(args.out / "checkpoints" / "last")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
