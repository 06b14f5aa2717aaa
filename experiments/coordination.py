"""``cav-report coordination``: the learned policies across training seeds, against the rules, and
the bars the shipped seed must pass.

Input: a ``cav-compare`` ``results.json`` whose groups hold the rules (``sumo``, ``signal``,
``accelerate``), the hand-written ``glide`` and ``yield``, the limit, and one row per training
seed of the learned policy, added with ``--add "<prefix> s<K>=<cav-eval JSON>"`` (every row on the
same held-out episodes). Per density and protocol it reports:

- each seed's speed and delay with the paired difference against ``accelerate`` and against the
  best of the rules (episode by episode);
- the across-seed mean and 95 % CI of the seeds' mean speeds (Student's t over seeds, so three
  seeds give a wide interval: that is the honest width);
- the bars, on the shipped seed (``--shipped``; chosen before this report, on the trainer's
  selection seeds, never on these episodes): at 300 veh/h/lane its speed at least 10 % above the
  best rule's with a lower mean delay; at other densities at least equal to the best rule within
  the CI of the paired difference and never worse in delay; every seed at least equal to
  ``accelerate`` (the upper end of its paired difference's CI at 0 or above); no collision.

Writes ``coordination.md`` and ``coordination.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

from experiments.compare import RULES
from sim_bridge.stats import mean_ci95, paired_difference

SPEED_MARGIN = {300.0: 0.10}
"""Densities where the shipped policy must beat the best rule by a share of its speed (else it
must equal it within its CI)."""


def _speeds(cell: dict[str, Any]) -> list[float]:
    return [float(r["avg_speed_mps"]) for r in cell["episodes"]]


def _delays(cell: dict[str, Any]) -> list[float]:
    return [float(r["mean_delay_s"]) for r in cell["episodes"]]


def seed_rows(cells: dict[str, dict[str, Any]], prefix: str) -> dict[int, str]:
    """Training seed -> the cell label of ``<prefix> s<K>`` rows."""
    pattern = re.compile(rf"^{re.escape(prefix)} s(\d+)$")
    found = {}
    for label in cells:
        match = pattern.match(label)
        if match:
            found[int(match.group(1))] = label
    return dict(sorted(found.items()))


def summarise_group(group: dict[str, Any], prefix: str, shipped_seed: int | None) -> dict[str, Any]:
    """The seeds, the across-seed figures and the bars of one density and protocol."""
    cells = group["cells"]
    density = float(group["density"])
    rules = [p for p in RULES if p in cells]
    if "accelerate" not in cells or not rules:
        raise ValueError(f"the group at {density:g} ({group['protocol']}) has no accelerate row")
    best = max(rules, key=lambda p: cells[p]["mean"]["avg_speed_mps"])
    best_speed = cells[best]["mean"]["avg_speed_mps"]
    best_delay = cells[best]["mean"]["mean_delay_s"]
    seeds = seed_rows(cells, prefix)
    if not seeds:
        raise ValueError(f"no '{prefix} s<K>' rows at {density:g} ({group['protocol']})")
    per_seed = {}
    for seed, label in seeds.items():
        cell = cells[label]
        vs_acc = paired_difference(_speeds(cell), _speeds(cells["accelerate"]))
        vs_best = paired_difference(_speeds(cell), _speeds(cells[best]))
        delay_vs_best = paired_difference(_delays(cell), _delays(cells[best]))
        per_seed[seed] = {
            "label": label,
            "speed": cell["mean"]["avg_speed_mps"], "speed_ci95": cell["ci95"]["avg_speed_mps"],
            "delay": cell["mean"]["mean_delay_s"], "collisions": cell["mean"]["collisions"],
            "vs_accelerate": vs_acc, "vs_best_rule": vs_best,
            "delay_vs_best_rule": delay_vs_best,
            "ratio_to_best_rule": cell["mean"]["avg_speed_mps"] / best_speed,
            "at_least_accelerate": vs_acc[0] + vs_acc[1] >= 0.0,
        }
    speeds = [row["speed"] for row in per_seed.values()]
    across = mean_ci95(speeds) if len(speeds) > 1 else (speeds[0], float("nan"))
    shipped = shipped_seed if shipped_seed in per_seed else next(iter(per_seed))
    row = per_seed[shipped]
    margin = SPEED_MARGIN.get(density)
    if margin is not None:
        speed_bar = {"rule": f">= {1 + margin:.2f} x {best} ({(1 + margin) * best_speed:.2f})",
                     "met": row["speed"] >= (1 + margin) * best_speed}
        delay_bar = {"rule": f"mean delay below {best}'s ({best_delay:.2f} s)",
                     "met": row["delay"] < best_delay}
    else:
        diff, half = row["vs_best_rule"]
        speed_bar = {"rule": f"at least {best} within its CI", "met": diff + half >= 0.0}
        ddiff, dhalf = row["delay_vs_best_rule"]
        delay_bar = {"rule": f"delay never worse than {best}'s", "met": ddiff - dhalf <= 0.0}
    collision_free = all(cells[label]["mean"]["collisions"] == 0.0 for label in seeds.values())
    return {
        "density": density, "protocol": group["protocol"], "best_rule": best,
        "best_rule_speed": best_speed, "best_rule_delay": best_delay,
        "accelerate_speed": cells["accelerate"]["mean"]["avg_speed_mps"],
        "seeds": per_seed, "across_seeds": {"mean": across[0], "ci95": across[1],
                                            "n": len(speeds)},
        "shipped_seed": shipped,
        "bars": {"speed": speed_bar, "delay": delay_bar,
                 "every_seed_at_least_accelerate": {
                     "rule": "every seed's paired difference against accelerate reaches 0",
                     "met": all(r["at_least_accelerate"] for r in per_seed.values())},
                 "collision_free": {"rule": "0 collisions in every seed's episodes",
                                    "met": collision_free}},
    }


def markdown(summaries: list[dict[str, Any]], prefix: str) -> str:
    """The report's tables."""
    lines = []
    for s in summaries:
        lines += [f"### {s['density']:g} veh/h/lane, {s['protocol']}", "",
                  f"Best rule: `{s['best_rule']}` ({s['best_rule_speed']:.2f} m/s, delay "
                  f"{s['best_rule_delay']:.2f} s); `accelerate` {s['accelerate_speed']:.2f} m/s.",
                  "",
                  "| seed | speed m/s | delay s | collisions | vs accelerate m/s | "
                  "vs best rule m/s | x best rule |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for seed, row in s["seeds"].items():
            mark = " (shipped)" if seed == s["shipped_seed"] else ""
            lines.append(
                f"| {prefix} s{seed}{mark} | {row['speed']:.2f} ± {row['speed_ci95']:.2f} | "
                f"{row['delay']:.2f} | {row['collisions']:.2f} | "
                f"{row['vs_accelerate'][0]:+.2f} ± {row['vs_accelerate'][1]:.2f} | "
                f"{row['vs_best_rule'][0]:+.2f} ± {row['vs_best_rule'][1]:.2f} | "
                f"{row['ratio_to_best_rule']:.3f} |")
        across = s["across_seeds"]
        if across["n"] > 1:
            spread = (f"Across the {across['n']} seeds: {across['mean']:.2f} ± "
                      f"{across['ci95']:.2f} m/s (95 % CI over seeds).")
        else:
            spread = "One training seed: no interval across seeds."
        lines += ["", spread, "", "| bar | met |", "| --- | --- |"]
        for bar in s["bars"].values():
            lines.append(f"| {bar['rule']} | {'yes' if bar['met'] else '**no**'} |")
        lines.append("")
    return "\n".join(lines)


def add_coordination_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", type=Path, required=True,
                        help="a cav-compare results.json with the rules and the seed rows "
                             "(required)")
    parser.add_argument("--prefix", default="qmix",
                        help="seed rows are '<prefix> s<K>' (default: %(default)s)")
    parser.add_argument("--shipped", default="", metavar="DENSITY=SEED,...",
                        help="the seed shipped per density (default: none given, the first "
                             "seed)")
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for coordination.md and coordination.json (required)")


def main_coordination(args: argparse.Namespace) -> int:
    try:
        results = json.loads(args.results.read_text())
        shipped = {float(d): int(k) for d, k in
                   (item.split("=") for item in args.shipped.split(",") if item)}
        summaries = [summarise_group(g, args.prefix, shipped.get(float(g["density"])))
                     for g in results["groups"]]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        print(f"cav-report coordination: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    table = markdown(summaries, args.prefix)
    (args.out / "coordination.md").write_text(table + "\n")
    (args.out / "coordination.json").write_text(json.dumps(summaries, indent=1, allow_nan=True))
    print(table)
    return 0
