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

With ``--wire`` the impairment sits on the link between two hosts instead (``--split-hosts
--wire DELAY_MS:LOSS``, :mod:`stack.wire`): Ethernet frames are delayed and lost below DDS, where
reliable QoS can repair a loss and best effort cannot, and ``--qos reliable,best-effort`` runs
every cell under each reliability of the per-state topics (``cav-launch --qos``): the measure
of what the QoS choice changes under loss. Lost / offered then counts frames, and the table adds
the link's bytes over the whole run (both ways, bring-up included, retransmissions and
acknowledgements too) per step. In the JSON, ``messages_lost`` and ``messages_offered`` then
count frames (``"impaired": "wire"``).

Writes ``impairment.md`` and ``impairment.json`` (every cell's figures) under ``--out``; each
cell's ``cav-launch`` JSON, bag and logs are kept under ``--out/runs/`` (git ignores them) and
reused when complete (a killed table resumes).

Every run uses the ROS domain ``--domain-id`` (default: ``ROS_DOMAIN_ID`` if set; else each cell
a domain of its own from a range derived from the process id). A cell whose run fails (the
launcher refuses it, or it ends ``failed``: a busy domain, a dead node) stops the table with a
message naming the cell, its status, failures and logs, and exit 1: the cells finished so far
stay for a resume, and ``--out/INCOMPLETE`` says that the folder holds no table of this run (it
goes when a table is written; a table left there by an earlier run is not this run's).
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

from bags.decode import read_bag_episodes
from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from msgs_schema.observation import OBS_FIELDS
from msgs_schema.topics import QOS_RELIABILITIES
from sim_bridge.config import parse_number_list
from sim_bridge.stats import ci95

DEFAULT_DELAYS_MS = (0.0, 20.0, 50.0)
DEFAULT_LOSSES = (0.0, 0.05, 0.2)
MAX_DOMAIN_ID = 232
"""The largest ROS domain id (``cav-launch``'s bound, :data:`stack.launch.MAX_DOMAIN_ID`)."""
INCOMPLETE = "INCOMPLETE"
"""The marker a failed table leaves in ``--out``."""


class CellError(RuntimeError):
    """A cell's run did not end complete (or its figures do not add up)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for impairment.md, impairment.json and every cell's run "
                             "(required)")
    parser.add_argument("--delays", default=",".join(f"{d:g}" for d in DEFAULT_DELAYS_MS),
                        help="comma-separated mean one-way delays, ms (default: %(default)s)")
    parser.add_argument("--losses", default=",".join(f"{x:g}" for x in DEFAULT_LOSSES),
                        help="comma-separated shares of messages lost (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=3,
                        help="episodes of every cell, the same seeds (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=7000,
                        help="seed of the first episode (default: %(default)s)")
    parser.add_argument("--policy", default="default",
                        help="the CAV nodes' policy, as cav-launch --policy (default: "
                             "%(default)s, the density's shipped policy)")
    parser.add_argument("--density", type=float, default=DEFAULT_DENSITY_VEH_H_LANE,
                        help="veh/h/lane (default: %(default)g)")
    parser.add_argument("--split-hosts", action="store_true",
                        help="every run with the bridge and the nodes on two hosts")
    parser.add_argument("--wire", action="store_true",
                        help="impair the link between the two hosts (frames, below DDS) "
                             "instead of the nodes' messages; implies --split-hosts")
    parser.add_argument("--qos", default="reliable",
                        help="reliabilities of the per-state topics to run every cell under "
                             "(comma-separated: reliable, best-effort; default: %(default)s)")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID of every run (default: ROS_DOMAIN_ID if set, else "
                             "a domain per cell derived from the process id)")


def domain_of(args: argparse.Namespace) -> int | None:
    """The domain every run uses (``--domain-id``, else ``ROS_DOMAIN_ID``), ``None`` for the
    derived ones; ``ValueError`` naming where a bad one came from."""
    if args.domain_id is not None:
        value, source = str(args.domain_id), "--domain-id"
    elif os.environ.get("ROS_DOMAIN_ID", "").strip():
        value, source = os.environ["ROS_DOMAIN_ID"].strip(), "ROS_DOMAIN_ID"
    else:
        return None
    try:
        domain = int(value)
    except ValueError:
        raise ValueError(f"{source} {value!r} must be a ROS domain id in "
                         f"[0, {MAX_DOMAIN_ID}]") from None
    if not 0 <= domain <= MAX_DOMAIN_ID:
        raise ValueError(f"{source} {domain} must be a ROS domain id in [0, {MAX_DOMAIN_ID}]")
    return domain


Cell = tuple[str, float, float]
"""``(qos, delay_ms, loss)``."""


def _cell_name(cell: Cell, wire: bool = False) -> str:
    qos, delay_ms, loss = cell
    base = f"d{delay_ms:g}ms-l{loss:g}"
    if not wire and qos == "reliable":
        return base  # the nodes' injector table's own names (its cached runs stay valid)
    return f"{'wire-' if wire else ''}{qos}-{base}"


def run_cell(args: argparse.Namespace, cell: Cell, domain: int) -> dict:
    """One real-time run of the stack for the cell (or the one already on disk)."""
    qos, delay_ms, loss = cell
    name = _cell_name(cell, args.wire)
    runs = args.out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    path = runs / f"{name}.json"
    bag = runs / f"{name}-bag"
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
            "--run-dir", str(runs / name), "--domain-id", str(domain),
            "--record", str(bag), "--no-markers", "--qos", qos]
    if args.wire:  # the wire relay runs in every cell, the unimpaired one too (0 ms, 0 %)
        argv += ["--wire", f"{delay_ms:g}:{loss:g}"]
    elif delay_ms > 0 or loss > 0:
        argv += ["--impair", f"{delay_ms:g}:{loss:g}"]
    if args.split_hosts or args.wire:
        argv.append("--split-hosts")
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"[impairment] {name}: {' '.join(argv[2:])}", flush=True)
    code = subprocess.run(argv, env=env, check=False, stdout=subprocess.DEVNULL).returncode
    logs = runs / name / "logs"
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError):
        raise CellError(f"cell {name}: cav-launch exited with {code} and wrote no results "
                         f"(its message is above; logs in {logs})") from None
    if report.get("status") != "complete":
        raise CellError(f"cell {name}: the run ended {report.get('status')} (cav-launch exit "
                         f"{code}): {'; '.join(report.get('failures') or []) or 'no reason'}; "
                         f"logs in {logs}")
    return report


def _mean_ci(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(ci95(values))


def coverage(bag: Path) -> tuple[int, int, int]:
    """``(occupied, fallback, uncovered)`` slot-steps of a bag's episodes, from the step status:
    ``uncovered`` occupied slot-steps had neither a valid command applied nor the fallback."""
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
        raise CellError(f"{bag}: {fallback_in_bag} fallback slot-steps in the bag, "
                           f"{fallback} in the run's report")
    hosts = report.get("hosts") or {}
    if "wire_frames" in hosts:  # frames on the wire between the hosts
        ways = [hosts["wire_frames"][k] for k in ("road_side_to_vehicles",
                                                  "vehicles_to_road_side")]
        lost = sum(way["lost"] for way in ways)
        offered = sum(way["offered"] for way in ways)
    else:  # messages at the nodes' injectors
        nodes = (report.get("impairment") or {}).get("nodes", {})
        lost = sum(n["inbound"]["lost"] + n["outbound"]["lost"] for n in nodes.values())
        offered = sum(n["inbound"]["offered"] + n["outbound"]["offered"] for n in nodes.values())
    steps = sum(e["steps"] for e in episodes)
    link_bytes = sum((hosts.get("link_bytes") or {}).values())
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
        "link_bytes_per_step": link_bytes / steps if steps and link_bytes else None,
    }


def table(cells: dict[Cell, dict[str, Any]], args: argparse.Namespace) -> str:
    where = ("the relay on the link between the two hosts delays (exponential, mean below) and "
             "loses Ethernet frames both ways, below DDS" if args.wire else
             "the CAV nodes' injector delays (exponential, mean below) and loses messages both "
             "ways")
    unit = "frames" if args.wire else "messages"
    lines = [
        f"Real-time runs at 10 Hz, policy `{args.policy}`, {args.density:g} veh/h/lane, warm "
        f"start, seeds {args.seed}..{args.seed + args.episodes - 1} in every cell; {where}. "
        "Mean ± 95 % CI over episodes; differences paired by seed against 0 ms, 0 % under the "
        "same QoS.",
        "",
        "| QoS | delay ms | loss | deadline misses | fallback slot-steps (share) | late cmds | "
        "invalid cmds | uncovered | collisions | speed m/s | vs unimpaired | delay s | "
        f"vs unimpaired | {unit} lost / offered | link kB/step |",
        "| " + " | ".join(["---"] * 15) + " |",
    ]
    for (qos, delay_ms, loss), c in sorted(cells.items()):
        per_step = c.get("link_bytes_per_step")
        lines.append(
            f"| {qos} | {delay_ms:g} | {loss:.0%} | {c['deadline_misses']} | "
            f"{c['fallback_steps']} ({c['fallback_share']:.1%}) | {c['late_commands']} | "
            f"{c['invalid_commands']} | {c['uncovered_slot_steps']} | {c['collisions']} | "
            f"{c['speed_mps'][0]:.2f} ± {c['speed_mps'][1]:.2f} | "
            f"{c['speed_vs_unimpaired_mps'][0]:+.2f} ± {c['speed_vs_unimpaired_mps'][1]:.2f} | "
            f"{c['delay_s'][0]:.2f} ± {c['delay_s'][1]:.2f} | "
            f"{c['delay_vs_unimpaired_s'][0]:+.2f} ± {c['delay_vs_unimpaired_s'][1]:.2f} | "
            f"{c['messages_lost']} / {c['messages_offered']} | "
            f"{'-' if per_step is None else f'{per_step / 1000:.1f}'} |"
        )
    holds = all(c["collisions"] == 0 and c["uncovered_slot_steps"] == 0 for c in cells.values())
    lines += ["", f"0 collisions in every cell and every missed command covered by the "
                  f"fallback: {'yes' if holds else 'NO'}."]
    return "\n".join(lines) + "\n"


def main_impairment(args: argparse.Namespace) -> int:
    """Run (or reuse) every cell, then write the table and the JSON."""
    try:
        delays = parse_number_list(args.delays, "--delays", minimum=0.0)
        losses = parse_number_list(args.losses, "--losses", minimum=0.0, maximum=1.0)
        qos_list = [q for q in args.qos.split(",") if q]
        if 0.0 not in delays or 0.0 not in losses:
            raise ValueError("--delays and --losses must include 0 (the unimpaired cell)")
        if args.episodes < 1 or args.seed < 0:
            raise ValueError("--episodes must be >= 1 and --seed >= 0")
        if not qos_list or any(q not in QOS_RELIABILITIES for q in qos_list):
            raise ValueError(f"--qos {args.qos!r}: expected a comma-separated list of "
                             f"{', '.join(QOS_RELIABILITIES)}")
        fixed_domain = domain_of(args)
    except ValueError as exc:
        print(f"cav-report: {exc}", file=sys.stderr)
        return 2
    base_domain = 150 + os.getpid() % 50
    grid = [(q, d, x) for q in qos_list for d in delays for x in losses]
    marker = args.out / INCOMPLETE
    reports: dict[Cell, dict[str, Any]] = {}
    try:
        for k, cell in enumerate(grid):
            domain = fixed_domain if fixed_domain is not None else base_domain + k % 30
            reports[cell] = run_cell(args, cell, domain)
        cells = {
            cell: summarise(report, reports[(cell[0], 0.0, 0.0)],
                            args.out / "runs" / f"{_cell_name(cell, args.wire)}-bag")
            for cell, report in reports.items()
        }
    except (CellError, OSError) as exc:
        done = [_cell_name(c, args.wire) for c in reports]
        missing = [_cell_name(c, args.wire) for c in grid if c not in reports]
        with_table = [f for f in ("impairment.md", "impairment.json") if (args.out / f).exists()]
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            marker.write_text(
                f"cav-report impairment did not finish: {exc}\n"
                f"cells finished (kept under runs/, reused by the next run): "
                f"{', '.join(done) or 'none'}\n"
                f"cells not run or failed: {', '.join(missing) or 'none'}\n"
                + (f"{' and '.join(with_table)} here are not of this run.\n" if with_table
                   else ""))
        except OSError:
            pass
        print(f"cav-report: impairment: {exc}", file=sys.stderr)
        print(f"cav-report: no table written; {marker} says what is missing", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    marker.unlink(missing_ok=True)
    text = table(cells, args)
    title = ("# Lost frames on the wire, reliable against best effort" if args.wire else
             "# Late and lost messages")
    (args.out / "impairment.md").write_text(f"{title}\n\n{text}")
    (args.out / "impairment.json").write_text(json.dumps({
        "policy": args.policy, "density": args.density, "seeds": [args.seed, args.episodes],
        "impaired": "wire" if args.wire else "nodes",
        "cells": [{"qos": q, "delay_ms": d, "loss": x, **cells[(q, d, x)]}
                  for q, d, x in sorted(cells)],
    }, indent=1, allow_nan=False))
    print(text)
    print(f"wrote {args.out / 'impairment.md'} and {args.out / 'impairment.json'}")
    return 0
