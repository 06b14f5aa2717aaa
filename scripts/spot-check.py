#!/usr/bin/env python3
"""Re-run the first episodes of committed evaluation records and compare them bit for bit.

Each argument is a ``cav-eval --json`` record (``policy``, ``config``, ``episodes`` with their
seeds). The script rebuilds the run from the record alone, with today's code: the recorded
configuration read as ``sim_bridge.config.recorded_values`` reads an older one, the policy by
name or checkpoint folder. It runs the record's first ``--episodes`` episodes on their own seeds
and compares every metric of every episode with ``==`` (floats included). A checkpoint recorded
as ``runs/...`` is looked up under ``results/`` when the path itself is gone
(``results/<figure>/runs/...`` holds the committed ones). Exit 0 when every episode matches,
1 otherwise; one line per record.

Usage: .venv/bin/python scripts/spot-check.py [--episodes K] RECORD.json [...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_bridge.config import EnvConfig, recorded_values
from stack.run_setup import set_up_run
from training.rollout import run_episodes

SKIP = {"seed", "speed_series", "fuel_series"}
"""Compared separately (the seed) or not part of every record (the series)."""


def _policy(recorded: str, record_path: Path) -> str:
    """The policy argument that rebuilds ``recorded`` (``checkpoint:PATH`` -> a folder)."""
    if not recorded.startswith("checkpoint:"):
        return recorded
    path = Path(recorded.split(":", 1)[1])
    if (path / "meta.json").is_file():
        return str(path)
    # runs/<figure>/<run>/checkpoints/<which> is committed as results/<figure>/runs/<run>/...
    found = sorted(Path("results").glob(f"*/runs/{'/'.join(path.parts[-3:])}"))
    if found:
        return str(found[0])
    raise SystemExit(f"{record_path}: checkpoint {path} not found (nor under results/)")


def check(record_path: Path, episodes: int) -> bool:
    record: dict[str, Any] = json.loads(record_path.read_text())
    config = dict(record["config"])
    flat = {**config.pop("scenario"), **config}
    # What an older record meant (a missing warm-up driver was SUMO's, a deprecated name maps).
    values = recorded_values(flat)
    policy = _policy(record["policy"], record_path)
    overrides = {k: v for k, v in values.items() if k != "cav_driver"}
    setup = set_up_run(policy, EnvConfig.from_kwargs(**values).scenario.density_veh_h_lane,
                       overrides, {}, prog=None)
    wanted = record["episodes"][:episodes]
    first = wanted[0]["seed"]
    if [e["seed"] for e in wanted] != list(range(first, first + len(wanted))):
        raise SystemExit(f"{record_path}: the first episodes' seeds are not consecutive")
    again = run_episodes(setup.team, len(wanted), first, setup.config)
    differing = []
    for old, new in zip(wanted, again, strict=True):
        keys = set(old) - SKIP  # every figure recorded (metrics added since have no old value)
        for key in sorted(keys):
            if old.get(key) != new.get(key):
                differing.append(f"seed {old['seed']} {key}: {old.get(key)!r} -> {new.get(key)!r}")
    what = f"{record_path} ({record['policy']}, {len(wanted)} episodes from seed {first})"
    if differing:
        print(f"DIFFERS {what}: " + "; ".join(differing[:5]))
        return False
    print(f"same    {what}: every metric equal")
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("records", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=3,
                        help="episodes per record (default: %(default)s)")
    args = parser.parse_args(argv)
    results = [check(path, args.episodes) for path in args.records]
    return 0 if all(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
