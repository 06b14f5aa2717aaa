"""``cav-report impairment``: what late and lost messages do to the stack, in one table.

Every cell is a real-time run of the whole stack at 10 Hz (``cav-launch --mode realtime``,
bridge + 8 CAV node processes) whose CAV nodes talk through the seeded fault injector
(``--impair DELAY_MS:LOSS``, :mod:`cav_core.impairment`): mean one-way delay x share of messages
lost, both directions. Every cell runs the same episodes (seeds ``--seed`` .. ``--seed +
--episodes - 1``, warm-started), the injector seeded alike. Per cell: deadline misses (steps
whose work overran the 100 ms period), fallback slot-steps (and their share of the occupied
slot-steps), late and invalid commands, collisions, and the policy's speed and delay, mean ±
95 % CI over episodes, with the paired difference against the unimpaired cell (0 ms, 0 %) on
the same seeds; plus what the injectors lost. The table holds when every cell has 0
collisions and the fallback covered every command that did not arrive in time: each run records
a lean bag, and its step status (what the bridge applied, slot by slot) must show, for every
occupied slot-step, either the agent's valid command or the fallback (``uncovered`` counts the
others and must be 0).

Writes ``impairment.md`` and ``impairment.json`` (every cell's figures) under ``--out``; each
cell's ``cav-launch`` JSON, bag and logs are kept under ``--out/runs/`` (git ignores them) and
reused when complete (a killed table resumes).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.stats import ci95

DEFAULT_DELAYS_MS = (0.0, 20.0, 50.0)
DEFAULT_LOSSES = (0.0, 0.05, 0.2)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--delays", default=",".join(f"{d:g}" for d in DEFAULT_DELAYS_MS),
                        help="mean one-way delays, ms")
    parser.add_argument("--losses", default=",".join(f"{x:g}" for x in DEFAULT_LOSSES),
                        help="shares of messages lost")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=7000)
    parser.add_argument("--policy", default="default")
    parser.add_argument("--density", type=float, default=150.0)
    parser.add_argument("--split-hosts", action="store_true",
                        help="every run with the bridge and the nodes on two hosts")


def _cell_name(delay_ms: float, loss: float) -> str:
    return f"d{delay_ms:g}ms-l{loss:g}"


def run_cell(args: argparse.Namespace, delay_ms: float, loss: float, domain: int) -> dict:
    """One real-time run of the stack for the cell (or the one already on disk)."""
    runs = args.out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    path = runs / f"{_cell_name(delay_ms, loss)}.json"
    bag = runs / f"{_cell_name(delay_ms, loss)}-bag"
    if path.exists() and (bag / "metadata.yaml").exists():
        report = json.loads(path.read_text())
        if report.get("status") == "complete":
            return report
    for stale in (path, bag):  # an unfinished cell runs again from scratch
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()
    argv = [sys.executable, "-m", "stack.launch", "--mode", "realtime", "--policy",
            args.policy, "--density", str(args.density), "--episodes", str(args.episodes),
            "--seed", str(args.seed), "--set", "warmup_steps=300", "--json", str(path),
            "--run-dir", str(runs / _cell_name(delay_ms, loss)), "--domain-id", str(domain),
            "--record", str(bag), "--no-markers"]
    if delay_ms > 0 or loss > 0:
        argv += ["--impair", f"{delay_ms:g}:{loss:g}"]
    if args.split_hosts:
        argv.append("--split-hosts")
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"[impairment] {_cell_name(delay_ms, loss)}: {' '.join(argv[2:])}", flush=True)
    subprocess.run(argv, env=env, check=False, stdout=subprocess.DEVNULL)
    report = json.loads(path.read_text())
    if report.get("status") != "complete":
        raise RuntimeError(f"the run of {_cell_name(delay_ms, loss)} ended {report['status']}: "
                           f"{report.get('failures')}")
    return report


def _mean_ci(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(ci95(values))


def coverage(bag: Path) -> tuple[int, int, int]:
    """``(occupied, fallback, uncovered)`` slot-steps of a bag's episodes, from the step status:
    ``uncovered`` occupied slot-steps had neither a valid command applied nor the fallback."""
    from msgs_schema.observation import OBS_FIELDS
    from training.bags import read_bag_episodes

    occupied_total = fallback_total = uncovered = 0
    for episode in read_bag_episodes(bag):
        occupied = episode.obs[:-1, :, OBS_FIELDS.index("occupied")] > 0.5
        covered = (episode.actions >= 0) | episode.fallback
        occupied_total += int(occupied.sum())
        fallback_total += int(episode.fallback.sum())
        uncovered += int((occupied & ~covered).sum())
    return occupied_total, fallback_total, uncovered


def summarise(
    report: dict[str, Any], baseline: dict[str, Any], bag: Path
) -> dict[str, Any]:
    """A cell's figures from its ``cav-launch`` report and bag (and the unimpaired report)."""
    episodes = report["episodes"]
    base = {e["seed"]: e for e in baseline["episodes"]}
    speed = [e["avg_speed_mps"] for e in episodes]
    delay = [e["mean_delay_s"] for e in episodes]
    d_speed = [e["avg_speed_mps"] - base[e["seed"]]["avg_speed_mps"] for e in episodes]
    d_delay = [e["mean_delay_s"] - base[e["seed"]]["mean_delay_s"] for e in episodes]
    occupied, fallback_in_bag, uncovered = coverage(bag)
    fallback = sum(e["fallback_steps"] for e in episodes)
    if fallback_in_bag != fallback:
        raise RuntimeError(f"{bag}: {fallback_in_bag} fallback slot-steps in the bag, "
                           f"{fallback} in the run's report")
    nodes = (report.get("impairment") or {}).get("nodes", {})
    lost = sum(n["inbound"]["lost"] + n["outbound"]["lost"] for n in nodes.values())
    offered = sum(n["inbound"]["offered"] + n["outbound"]["offered"] for n in nodes.values())
    return {
        "episodes": len(episodes),
        "deadline_misses": report["deadline_misses"],
        "fallback_steps": fallback,
        "fallback_share": fallback / occupied if occupied else 0.0,
        "late_commands": sum(e["late_commands"] for e in episodes),
        "invalid_commands": sum(e["invalid_commands"] for e in episodes),
        "occupied_slot_steps": occupied,
        "uncovered_slot_steps": uncovered,
        "collisions": sum(e["collisions"] for e in episodes),
        "speed_mps": _mean_ci(speed),
        "delay_s": _mean_ci(delay),
        "speed_vs_unimpaired_mps": _mean_ci(d_speed),
        "delay_vs_unimpaired_s": _mean_ci(d_delay),
        "messages_lost": lost,
        "messages_offered": offered,
    }


def table(cells: dict[tuple[float, float], dict[str, Any]], args: argparse.Namespace) -> str:
    lines = [
        f"Real-time runs at 10 Hz, policy `{args.policy}`, {args.density:g} veh/h/lane, warm "
        f"start, seeds {args.seed}..{args.seed + args.episodes - 1} in every cell; the CAV "
        "nodes' injector delays (exponential, mean below) and loses messages both ways. "
        "Mean ± 95 % CI over episodes; differences paired by seed against 0 ms, 0 %.",
        "",
        "| delay ms | loss | deadline misses | fallback slot-steps (share) | late cmds | "
        "invalid cmds | uncovered | collisions | speed m/s | vs unimpaired | delay s | "
        "vs unimpaired | lost / offered |",
        "| " + " | ".join(["---"] * 13) + " |",
    ]
    for (delay_ms, loss), c in sorted(cells.items()):
        lines.append(
            f"| {delay_ms:g} | {loss:.0%} | {c['deadline_misses']} | {c['fallback_steps']} "
            f"({c['fallback_share']:.1%}) | {c['late_commands']} | {c['invalid_commands']} | "
            f"{c['uncovered_slot_steps']} | {c['collisions']} | "
            f"{c['speed_mps'][0]:.2f} ± {c['speed_mps'][1]:.2f} | "
            f"{c['speed_vs_unimpaired_mps'][0]:+.2f} ± {c['speed_vs_unimpaired_mps'][1]:.2f} | "
            f"{c['delay_s'][0]:.2f} ± {c['delay_s'][1]:.2f} | "
            f"{c['delay_vs_unimpaired_s'][0]:+.2f} ± {c['delay_vs_unimpaired_s'][1]:.2f} | "
            f"{c['messages_lost']} / {c['messages_offered']} |"
        )
    holds = all(c["collisions"] == 0 and c["uncovered_slot_steps"] == 0 for c in cells.values())
    lines += ["", f"0 collisions in every cell and every missed command covered by the "
                  f"fallback: {'yes' if holds else 'NO'}."]
    return "\n".join(lines) + "\n"


def main_impairment(args: argparse.Namespace) -> int:
    """Run (or reuse) every cell, then write the table and the JSON."""
    try:
        delays = [float(d) for d in args.delays.split(",") if d]
        losses = [float(x) for x in args.losses.split(",") if x]
        if 0.0 not in delays or 0.0 not in losses:
            raise ValueError("--delays and --losses must include 0 (the unimpaired cell)")
        if args.episodes < 1 or args.seed < 0:
            raise ValueError("--episodes must be >= 1 and --seed >= 0")
    except ValueError as exc:
        print(f"cav-report: {exc}", file=sys.stderr)
        return 2
    domain = 150 + os.getpid() % 50
    reports = {}
    for k, (delay_ms, loss) in enumerate((d, x) for d in delays for x in losses):
        reports[(delay_ms, loss)] = run_cell(args, delay_ms, loss, domain + k % 30)
    baseline = reports[(0.0, 0.0)]
    cells = {
        (d, x): summarise(report, baseline, args.out / "runs" / f"{_cell_name(d, x)}-bag")
        for (d, x), report in reports.items()
    }
    args.out.mkdir(parents=True, exist_ok=True)
    text = table(cells, args)
    (args.out / "impairment.md").write_text("# Late and lost messages\n\n" + text)
    (args.out / "impairment.json").write_text(json.dumps({
        "policy": args.policy, "density": args.density, "seeds": [args.seed, args.episodes],
        "cells": [{"delay_ms": d, "loss": x, **cells[(d, x)]} for d, x in sorted(cells)],
    }, indent=1, allow_nan=False))
    print(text)
    print(f"wrote {args.out / 'impairment.md'} and {args.out / 'impairment.json'}")
    return 0
