"""``cav-report curves``: training runs side by side, learning curves and final checkpoints.

Why: comparing two recipes needs more than their final numbers. This report takes runs of the
same scenario, for example the paper's recipe and a cheaper one from the same seed, and puts
three things side by side:

- their learning curves against environment steps: the training reward (moving mean of 50
  episodes) and the greedy evaluations the trainer ran on the selection seeds. Every trainer
  evaluation runs the same selection seeds, so the curves compare point by point; the report
  checks that the runs' ``eval_seeds`` agree;
- their wall time, from ``metrics.csv``;
- their final checkpoints (``checkpoints/last``), evaluated on the same held-out episodes of the
  report stream (``--episodes`` from ``--seed``), each under its own run's scenario (its
  ``--set`` values, plus this command's ``--set``), with mean and 95 % CI.

Writes ``curves.png``, ``curves.md`` (the table) and ``curves.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cav_core.seeds import check_evaluation_seeds
from experiments.evaluate import evaluate_policy
from sim_bridge.config import parse_overrides
from sim_bridge.stats import mean_ci95

SMOOTH_EPISODES = 50
"""Width of the training reward's moving mean."""


def read_metrics(run: Path) -> list[dict[str, str]]:
    """The rows of a run's ``metrics.csv`` (``ValueError`` naming a folder that is not a run)."""
    path = run / "metrics.csv"
    if not path.is_file() or not (run / "config.json").is_file():
        raise ValueError(f"{run} is not a cav-train run folder (no metrics.csv or config.json)")
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def curve(rows: list[dict[str, str]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(env_steps, value)`` of the rows that have ``key``, in step order."""
    points = sorted((float(r["env_steps"]), float(r[key])) for r in rows if r.get(key, ""))
    return np.array([p[0] for p in points]), np.array([p[1] for p in points])


def moving_mean(values: np.ndarray, width: int = SMOOTH_EPISODES) -> np.ndarray:
    """Mean of the last ``width`` values at each point (fewer at the start)."""
    if len(values) == 0:
        return values
    cumsum = np.cumsum(np.insert(values, 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), width)
    return (cumsum[1:] - cumsum[np.arange(len(values)) + 1 - counts]) / counts


def evaluation_seeds(rows: list[dict[str, str]]) -> list[str]:
    """The ``eval_seeds`` of a run's greedy evaluations, in step order."""
    return [r["eval_seeds"] for r in sorted(
        (r for r in rows if r.get("eval_seeds", "")), key=lambda r: float(r["env_steps"]))]


def summarise(label: str, run: Path, rows: list[dict[str, str]]) -> dict[str, Any]:
    """What the table says of a run besides its held-out evaluation."""
    config = json.loads((run / "config.json").read_text())
    train = config["train"]
    training = [r for r in rows if r.get("episode_reward", "")]
    evals = sorted((r for r in rows if r.get("eval_seeds", "")),
                   key=lambda r: float(r["env_steps"]))
    final = evals[-1] if evals else {}
    return {
        "label": label, "run": str(run), "variant": train["variant"],
        "batch_size": train.get("batch_size"), "episodes_per_update": train.get(
            "episodes_per_update"), "device": config.get("device", "cpu"),
        "env_steps": int(float(training[-1]["env_steps"])) if training else 0,
        "updates": int(float(training[-1]["updates"] or 0)) if training else 0,
        "wall_min": max(float(r["wall_s"]) for r in rows) / 60.0 if rows else 0.0,
        "final_eval_speed": float(final["eval_speed"]) if final else None,
        "final_eval_reward": float(final["eval_reward"]) if final else None,
        "final_eval_seeds": final.get("eval_seeds"),
        "env": train.get("env", {}), "density": float(train["density"]),
    }


def plot(runs: list[tuple[str, list[dict[str, str]]]], path: Path, title: str) -> None:
    """Training reward and the greedy evaluations' reward and speed against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_train, ax_reward, ax_speed) = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for label, rows in runs:
        x, y = curve(rows, "episode_reward")
        ax_train.plot(x, moving_mean(y), label=label)
        ex, ey = curve(rows, "eval_reward")
        ax_reward.plot(ex, ey, "o-", markersize=3, label=label)
        sx, sy = curve(rows, "eval_speed")
        ax_speed.plot(sx, sy, "o-", markersize=3, label=label)
    ax_train.set_ylabel(f"training reward\n(moving mean of {SMOOTH_EPISODES})")
    ax_reward.set_ylabel("greedy evaluation\nreward (selection seeds)")
    ax_speed.set_ylabel("greedy evaluation\nspeed m/s")
    ax_speed.set_xlabel("environment steps")
    for ax in (ax_train, ax_reward, ax_speed):
        ax.grid(alpha=0.3)
    ax_train.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cell(mean_ci: tuple[float, float] | None, digits: int = 2) -> str:
    if mean_ci is None:
        return "-"
    return f"{mean_ci[0]:.{digits}f} ± {mean_ci[1]:.{digits}f}"


def table(rows: list[dict[str, Any]], episodes: int, seed: int) -> str:
    """The markdown table of :func:`main`'s summaries."""
    lines = [
        f"Final checkpoints (`checkpoints/last`) on held-out seeds {seed}-{seed + episodes - 1} "
        f"({episodes} episodes, each under its run's scenario), mean ± 95 % CI; the trainer's "
        "last greedy evaluation (selection seeds) beside them.",
        "",
        "| run | recipe | updates | wall min | device | last trainer eval: speed, reward | "
        "held-out speed m/s | collisions/ep | episode reward |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        recipe = f"batch {r['batch_size']}, {r['episodes_per_update']} episodes/update"
        trainer = ("-" if r["final_eval_speed"] is None else
                   f"{r['final_eval_speed']:.2f}, {r['final_eval_reward']:.1f}")
        held = r.get("held_out", {})
        lines.append(
            f"| {r['label']} | {recipe} | {r['updates']:,} | {r['wall_min']:.1f} | "
            f"{r['device']} | {trainer} | {_cell(held.get('avg_speed_mps'))} | "
            f"{_cell(held.get('collisions'))} | {_cell(held.get('episode_reward'), 1)} |")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", action="append", required=True, metavar="LABEL=DIR",
                        help="a run folder and its label (repeatable; required)")
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for curves.png, curves.md and curves.json (required)")
    parser.add_argument("--episodes", type=int, default=100,
                        help="held-out episodes per final checkpoint (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=2_000_000,
                        help="first held-out seed (report stream; default: %(default)s)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="environment override of every held-out evaluation (repeatable; "
                             "default: none)")
    parser.add_argument("--title", default="learning curves",
                        help="title of the figure (default: %(default)s)")


def main_curves(args: argparse.Namespace) -> int:
    """Run the report; 2 with a message on bad input."""
    try:
        check_evaluation_seeds(args.seed, args.episodes, report=True)
        extra = parse_overrides(args.set)
        runs: list[tuple[str, Path, list[dict[str, str]]]] = []
        for item in args.run:
            label, sep, folder = item.partition("=")
            if not sep or not label:
                raise ValueError(f"--run {item!r}: give LABEL=DIR")
            runs.append((label, Path(folder), read_metrics(Path(folder))))
            if not (Path(folder) / "checkpoints" / "last").is_dir():
                raise ValueError(f"{folder} has no checkpoints/last")
    except ValueError as exc:
        print(f"cav-report curves: {exc}", file=sys.stderr)
        return 2
    seeds = {label: evaluation_seeds(rows) for label, _, rows in runs}
    common = min(len(s) for s in seeds.values())
    if len({tuple(s[:common]) for s in seeds.values()}) > 1:
        print("cav-report curves: note: the runs' greedy evaluations ran different seeds; "
              "their curves do not compare point by point", file=sys.stderr)
    summaries = []
    for label, run, rows in runs:
        summary = summarise(label, run, rows)
        overrides = {**summary["env"], **extra}
        result = evaluate_policy(str(run / "checkpoints" / "last"), summary["density"],
                                 overrides, args.seed, args.episodes)
        records = result["episodes"]
        summary["held_out"] = {key: mean_ci95([float(r[key]) for r in records])
                               for key in ("avg_speed_mps", "collisions", "episode_reward")}
        summary["held_out_episodes"] = [
            {k: r[k] for k in ("seed", "avg_speed_mps", "collisions", "episode_reward")}
            for r in records]
        summaries.append(summary)
        print(f"  {label}: held-out speed {_cell(summary['held_out']['avg_speed_mps'])} m/s",
              file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    plot([(label, rows) for label, _, rows in runs], args.out / "curves.png", args.title)
    text = table(summaries, args.episodes, args.seed)
    (args.out / "curves.md").write_text(f"# {args.title}\n\n{text}")
    (args.out / "curves.json").write_text(json.dumps(summaries, indent=1))
    print(text)
    return 0
