"""``python -m experiments.best_vs_last RUN...``: every given run's ``best`` against its ``last``
on the held-out episodes, the selection rule's verdict, and what chose ``best``.

Why: issue 31 asks that for every committed run ``best`` is not worse than ``last`` on the
held-out seeds beyond the interval of their paired difference. The campaigns' reports check
their own runs (:mod:`experiments.campaign_report`); this checks any others, such as the runs
committed before the rule, once :func:`training.confirm.confirm_kept_best` has brought them up
to it. Each checkpoint runs ``--episodes`` report-stream episodes under its run's own scenario,
cached beside the table by the digest of the weights (``best`` = ``last`` runs once). Writes
``--out``/``best_vs_last.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cav_core.seeds import REPORT_FIRST, check_evaluation_seeds
from experiments.campaign_report import COMPARED, best_minus_last, held_out
from sim_bridge.config import recorded_values
from training.confirm import LEGACY_RECORD


def chosen_by(run: Path) -> str:
    """What picked the run's ``best``: today's rule (``selection.json``), today's rule on the
    two networks an earlier rule kept (:data:`training.confirm.LEGACY_RECORD`), or nothing yet."""
    if (run / "selection.json").is_file():
        return "the rule (selection.json)"
    if (run / LEGACY_RECORD).is_file():
        record = json.loads((run / LEGACY_RECORD).read_text())
        return ("the rule on the old pick and last: old pick kept" if record["old_best_kept"]
                else "the rule on the old pick and last: best is last")
    return "an earlier rule (not brought up to today's)"


def scenario(run: Path) -> str:
    """The scenario ``run`` is judged in, as its ``config.json`` recorded it: the density and
    the environment fields it set (read as the version that wrote them meant them)."""
    train = json.loads((run / "config.json").read_text()).get("train", {})
    fields = recorded_values(train.get("env", {}))
    density = f"{float(train['density']):g} veh/h/lane" if "density" in train else "?"
    return ", ".join([density, *(f"{k}={v}" for k, v in sorted(fields.items()))])


def compare(run: Path, cache: Path, first_seed: int, episodes: int) -> dict[str, Any]:
    """``best - last`` of ``run`` on the held-out episodes, per figure ``{"mean", "ci95"}``,
    beside each checkpoint's mean speed and the scenario they ran in."""
    cache = cache / run.parent.parent.name  # runs of one name live in several results folders
    best, last = (held_out(run, name, cache, first_seed, episodes) for name in ("best", "last"))
    return {"run": str(run), "scenario": scenario(run), "chosen_by": chosen_by(run),
            "best_speed_mps": float(np.mean([r["avg_speed_mps"] for r in best])),
            "last_speed_mps": float(np.mean([r["avg_speed_mps"] for r in last])),
            **best_minus_last(best, last, str(run))}


def markdown(rows: list[dict[str, Any]], first_seed: int, episodes: int) -> str:
    lines = [f"# `best` against `last`, held out (seeds {first_seed:,}-"
             f"{first_seed + episodes - 1:,})", "",
             "Paired `best - last` on the same episodes, mean ± 95 % CI; `best` is not worse "
             "when neither its collisions are higher nor its reward lower beyond the interval.",
             "", "| run | scenario | best chosen by | speed m/s: best / last | best - last: "
             "speed m/s | collisions/ep | reward | not worse |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        cells = [f"{row[k]['mean']:+.2f} ± {row[k]['ci95']:.2f}" for k in COMPARED]
        lines.append(f"| {row['run']} | {row['scenario']} | {row['chosen_by']} | "
                     f"{row['best_speed_mps']:.2f} / {row['last_speed_mps']:.2f} | "
                     + " | ".join(cells)
                     + f" | {'yes' if row['best_not_worse'] else '**no**'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.best_vs_last",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=REPORT_FIRST)
    args = parser.parse_args(argv)
    try:
        check_evaluation_seeds(args.seed, args.episodes, report=True)
        for run in args.runs:
            if not (run / "checkpoints" / "best").is_dir() or not (run / "config.json").is_file():
                raise ValueError(f"{run} is not a run folder with checkpoints/best")
    except ValueError as exc:
        print(f"best_vs_last: {exc}", file=sys.stderr)
        return 2
    rows = [compare(run, args.out / "eval", args.seed, args.episodes) for run in args.runs]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "best_vs_last.json").write_text(json.dumps(
        {"held_out_seeds": [args.seed, args.seed + args.episodes - 1], "runs": rows},
        indent=1, allow_nan=False))
    text = markdown(rows, args.seed, args.episodes)
    (args.out / "best_vs_last.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
