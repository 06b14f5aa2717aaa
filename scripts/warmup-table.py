#!/usr/bin/env python3
"""The table of ``scripts/measure-warmup.sh``: every policy's warm average speed with the warm-up
driven by the policy under the road side (``warmup_driver=policy``) beside SUMO's warm-up
(``sumo``), at 150 and 300 veh/h/lane, with the share of the limit (``overpass``, measured the
same way), the box rule's rows, and ``accelerate`` over 20 continuous minutes on the same seeds.

Usage: scripts/warmup-table.py OUT   (the folder measure-warmup.sh wrote; prints markdown)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

DRIVERS = ("policy", "sumo")
DENSITIES = (150.0, 300.0)


def _cells(results: Path) -> dict[tuple[float, str], dict[str, Any]]:
    """(density, row label) -> cell of a cav-compare results.json."""
    document = json.loads(results.read_text())
    return {(float(group["density"]), label): cell
            for group in document["groups"] for label, cell in group["cells"].items()}


def _speed(cell: dict[str, Any] | None, limit: dict[str, Any] | None) -> str:
    if cell is None:
        return ""
    mean, half = cell["mean"]["avg_speed_mps"], cell["ci95"]["avg_speed_mps"]
    text = f"{mean:.2f} ± {half:.2f}"
    if limit is not None:
        text += f" ({100 * mean / limit['mean']['avg_speed_mps']:.1f} %)"
    if cell["mean"].get("collisions", 0.0):
        text += f", {cell['mean']['collisions']:.2f} coll./ep"
    return text


def main(out: Path) -> int:
    cells = {driver: _cells(out / driver / "results.json") for driver in DRIVERS}
    labels: list[str] = []
    for (_, label) in cells["policy"]:
        if label not in labels:
            labels.append(label)
    header = ["policy"] + [f"{density:g} warm, {driver} warm-up"
                           for density in DENSITIES for driver in DRIVERS]
    rows = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for label in labels:
        row = [f"`{label}`" if "," not in label else label]
        for density in DENSITIES:
            for driver in DRIVERS:
                row.append(_speed(cells[driver].get((density, label)),
                                  cells[driver].get((density, "overpass"))))
        rows.append("| " + " | ".join(row) + " |")
    print("Average speed of all vehicles, m/s, mean ± 95 % CI over 100 held-out episodes "
          "(seeds 2,000,000-2,000,099), in brackets the share of the limit `overpass` measured "
          "with the same warm-up; 0 collisions unless said.\n")
    print("\n".join(rows))
    print("\n`accelerate`, 20 minutes of continuous traffic after a 60 s warm-up, same seeds:\n")
    print("| density | speed m/s | policy-driven warm episodes / continuous | SUMO-driven warm "
          "episodes / continuous |")
    print("| --- | --- | --- | --- |")
    for density in DENSITIES:
        path = out / "continuous" / f"accelerate_{density:g}.json"
        if not path.is_file():
            continue
        report = json.loads(path.read_text())
        mean, half = report["mean"]["avg_speed_mps"], report["ci95"]["avg_speed_mps"]
        ratios = []
        for driver in DRIVERS:
            warm = cells[driver].get((density, "accelerate"))
            ratios.append(f"{100 * warm['mean']['avg_speed_mps'] / mean:.1f} %" if warm else "")
        collisions = sum(e["collisions"] for e in report["episodes"])
        print(f"| {density:g} | {mean:.2f} ± {half:.2f} ({collisions} collisions) | "
              f"{ratios[0]} | {ratios[1]} |")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__.splitlines()[-2], file=sys.stderr)
        raise SystemExit(2)
    raise SystemExit(main(Path(sys.argv[1])))
