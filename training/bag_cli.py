"""``cav-bag``: look into and repair bags recorded by the stack.

- ``cav-bag info BAG``: the episodes a bag decodes into (seed, steps, return, collisions,
  fallback slot-steps, how it ended);
- ``cav-bag recover BAG [--out DIR]``: rebuild a complete bag from one whose recorder was killed
  (no ``metadata.yaml``), keeping every message that reached the disk.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim_bridge.bags import recover_bag
from sim_bridge.config import ScenarioConfig
from sim_bridge.scenario import generate
from training.bags import BagError, read_bag_episodes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cav-bag", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="episodes in a bag")
    info.add_argument("bag", type=Path)
    recover = sub.add_parser("recover", help="rebuild a bag whose recorder was killed")
    recover.add_argument("bag", type=Path)
    recover.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if args.command == "recover":
        report = recover_bag(args.bag, args.out)
        print(f"recovered {report.messages} messages from {args.bag} into {report.recovered}")
        return 0
    entry = generate(ScenarioConfig()).junction_entry_m
    try:
        episodes = read_bag_episodes(args.bag, junction_entry_m=entry)
    except BagError as exc:
        print(f"cav-bag: {exc}", file=sys.stderr)
        return 1
    print(f"{args.bag}: {len(episodes)} complete episode(s)")
    for k, ep in enumerate(episodes):
        end = "terminated" if ep.terminated else "truncated" if ep.truncated else "?"
        print(f"  episode {k}: seed {ep.seed}, {ep.length} steps, return {ep.reward.sum():.2f}, "
              f"collisions {int(ep.collisions.sum())}, fallback slot-steps "
              f"{int(ep.fallback.sum())}, {end}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
