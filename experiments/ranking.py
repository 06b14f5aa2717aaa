"""Whether the paper's ranking holds: modified QMIX above original QMIX above PPO, across seeds.

The paper ranks its three methods by average speed with no collisions for the modified QMIX
(its table: 13.52, 11.32 and 10.48 m/s). ``python -m experiments.ranking
results/paper/methods.json`` reads a method table (:mod:`experiments.methods`) and, for each
checkpoint, density and shield setting, compares the methods pairwise in the paper's order
(``qmix`` against ``qmix-original``, ``qmix-original`` against ``mappo``): the difference of
their means across training seeds (each seed one run's mean over the same held-out episodes),
with a Welch 95 % interval (Student's t at the Welch-Satterthwaite degrees of freedom), in
speed and in collisions per episode. A pair is *above* when the first is faster beyond the
interval without more collisions beyond it, *below* in the mirror case, a *trade* when it is
faster with more collisions or slower with fewer, and *not different* otherwise; the ranking is
reproduced only if both pairs are *above*. Writes ``ranking.md`` and ``ranking.json`` beside
the table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.stats import t_quantile_975

PAPER_ORDER = ("qmix", "qmix-original", "mappo")
"""The paper's ranking, first to last (modified QMIX, original QMIX, PPO)."""
FIGURES = (("avg_speed_mps", "speed m/s"), ("collisions", "collisions/ep"))


def welch(a: Sequence[float], b: Sequence[float]) -> dict[str, float | None]:
    """``mean(a) - mean(b)`` and the half-width of its Welch 95 % interval (``None`` with fewer
    than 2 values on a side, where there is no spread to estimate)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    diff = float(x.mean() - y.mean())
    if x.size < 2 or y.size < 2:
        return {"mean": diff, "ci95": None}
    vx, vy = float(x.var(ddof=1)) / x.size, float(y.var(ddof=1)) / y.size
    se = math.sqrt(vx + vy)
    if se == 0.0:
        return {"mean": diff, "ci95": 0.0}
    dof = (vx + vy) ** 2 / (vx**2 / (x.size - 1) + vy**2 / (y.size - 1))
    return {"mean": diff, "ci95": t_quantile_975(max(1, math.floor(dof))) * se}


def order(speed: dict[str, float | None], collisions: dict[str, float | None]) -> str:
    """``above``, ``below``, ``trade`` (faster with more collisions, or slower with fewer, each
    beyond its interval) or ``not different`` (module docstring; without an interval, not
    different)."""
    s_mean, s_half = speed["mean"], speed["ci95"]
    c_mean, c_half = collisions["mean"], collisions["ci95"]
    if s_mean is None or s_half is None or c_mean is None or c_half is None:
        return "not different"
    faster, slower = s_mean > s_half, s_mean < -s_half
    more, fewer = c_mean > c_half, c_mean < -c_half
    if faster and not more:
        return "above"
    if slower and not fewer:
        return "below"
    return "trade" if (faster and more) or (slower and fewer) else "not different"


def rank(table: dict[str, Any]) -> list[dict[str, Any]]:
    """One entry per (checkpoint, density, shield) of ``table``'s cells: each method's per-seed
    means and the paper-order pairs with their verdicts."""
    groups: dict[tuple[str, float, bool], dict[str, list[dict[str, Any]]]] = {}
    for cell in table["cells"]:
        if cell["variant"] in PAPER_ORDER:
            key = (cell["checkpoint"], float(cell["density"]), bool(cell["shield"]))
            groups.setdefault(key, {})[cell["variant"]] = cell["runs"]
    out = []
    for (checkpoint, density, shield), runs in sorted(groups.items()):
        if not all(v in runs for v in PAPER_ORDER):
            continue
        per_seed = {v: {name: [float(r[name]) for r in runs[v]] for name, _ in FIGURES}
                    for v in PAPER_ORDER}
        pairs = []
        for first, second in itertools.pairwise(PAPER_ORDER):
            diffs = {name: welch(per_seed[first][name], per_seed[second][name])
                     for name, _ in FIGURES}
            pairs.append({"first": first, "second": second, **diffs,
                          "verdict": order(diffs["avg_speed_mps"], diffs["collisions"])})
        out.append({"checkpoint": checkpoint, "density": density, "shield": shield,
                    "seeds": {v: [int(r["seed"]) for r in runs[v]] for v in PAPER_ORDER},
                    "per_seed": per_seed, "pairs": pairs,
                    "reproduced": all(p["verdict"] == "above" for p in pairs)})
    return out


def _pm(value: dict[str, float | None]) -> str:
    mean, half = value["mean"], value["ci95"]
    assert mean is not None
    return f"{mean:+.2f}" + ("" if half is None else f" ± {half:.2f}")


def markdown(entries: list[dict[str, Any]]) -> str:
    lines = ["# The paper's ranking across seeds", "",
             "Modified QMIX (`qmix`) above original QMIX (`qmix-original`) above PPO (`mappo`)? "
             "Differences of the methods' means across training seeds (each seed one run's mean "
             "over the same held-out episodes), Welch 95 % intervals. *above*: faster beyond the "
             "interval without more collisions beyond it; *trade*: faster with more collisions, "
             "or slower with fewer.", "",
             "| checkpoint | density | shield | pair | speed m/s | collisions/ep | verdict |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for e in entries:
        for p in e["pairs"]:
            lines.append(f"| {e['checkpoint']} | {e['density']:g} | "
                         f"{'with' if e['shield'] else 'without'} | `{p['first']}` - "
                         f"`{p['second']}` | {_pm(p['avg_speed_mps'])} | {_pm(p['collisions'])} "
                         f"| {p['verdict']} |")
    lines.append("")
    for e in entries:
        lines.append(f"- {e['checkpoint']}, {e['density']:g} veh/h/lane, "
                     f"{'with' if e['shield'] else 'without'} the shield: the paper's ranking is "
                     f"{'reproduced' if e['reproduced'] else 'not reproduced'}.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.ranking",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("table", type=Path, help="a methods.json of cav-report methods")
    args = parser.parse_args(argv)
    try:
        entries = rank(json.loads(args.table.read_text()))
    except (OSError, ValueError, KeyError) as exc:
        print(f"ranking: {args.table}: {exc}", file=sys.stderr)
        return 2
    if not entries:
        print(f"ranking: {args.table} has no cell of all of {PAPER_ORDER}", file=sys.stderr)
        return 1
    text = markdown(entries)
    (args.table.parent / "ranking.md").write_text(text)
    (args.table.parent / "ranking.json").write_text(json.dumps(entries, indent=1,
                                                               allow_nan=False))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
