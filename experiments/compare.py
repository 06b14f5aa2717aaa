"""``cav-compare``: every policy beside the references, on the same seeds, in one table.

For each density and protocol (:data:`experiments.evaluate.PROTOCOLS`: ``cold``, ``warm``, or
``continuous:SECONDS``) every policy runs the same episodes (seeds ``S .. S+N-1``). The table gives
each metric's mean and 95 % confidence interval over the episodes, the paired difference of
average speed against the best rule (``sumo``, ``signal``, ``accelerate``: episode by episode, so
the traffic's own variance cancels) and the share of the gap from ``sumo`` (SUMO's drivers at
the priority junction) to the limit ``overpass`` (the ``accelerate`` rule driving the CAVs through
a junction where no movement conflicts with another: what CAVs could do with no conflicts at
all) that each policy closes: 0, no better than the priority junction; 1, the limit. Every other
policy is an ordinary row, ``overpass-sumo`` (SUMO's drivers at that conflict-free junction)
included. Writes ``results.json`` (per cell: config, mean, ci95, per-episode records without the
time series), ``table.md`` and ``speed.png`` (average speed with its interval, per cell).

``--add LABEL=FILE`` puts a run made elsewhere beside them (the JSON of ``cav-launch`` or
``cav-eval``: the ROS stack, say), as the row ``LABEL`` of every cell that runs its density and
protocol (its :data:`PROTOCOL_FIELDS`: episode and warm-up steps, warm-up driver, step length,
demand), whatever the protocol is called: a ``cav-eval --set episode_steps=50`` run joins
``--protocols cold --set episode_steps=50``. Its episodes must be the cells' seeds. A run that no
cell runs, one of other seeds and a label that is already a row are refused before any cell runs,
naming what differs.

Cells run in ``--workers`` spawned processes (libsumo holds one simulation per process); every
episode depends on its seed only, so the records are those of serial runs.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from cav_core.seeds import REPORT_FIRST, check_evaluation_seeds
from cav_nodes.policies import LIMIT_POLICY, REFERENCE_POLICIES
from experiments.evaluate import (
    CONTINUOUS_WARMUP_STEPS,
    PROTOCOLS,
    protocol_overrides,
    stale_reason,
)
from sim_bridge.config import EnvConfig, parse_number_list, parse_overrides, recorded_values
from sim_bridge.stats import gap_share, mean_ci95, paired_difference
from stack.run_setup import set_up_run
from training.collect import seed_blocks
from training.rollout import run_episodes

RULES = ("sumo", "signal", "accelerate")
"""The rule-based references a learned policy must beat."""
FLOOR, CEILING = "sumo", LIMIT_POLICY
"""The gap a policy closes runs from SUMO's drivers at the priority junction to the limit:
``accelerate`` through an overpass, where no movement conflicts with another."""
GAP_COLUMN = "share of the sumo-to-limit gap"
"""Title of the table's gap-share column."""
TABLE_KEYS = (
    ("avg_speed_mps", "speed m/s"),
    ("mean_delay_s", "delay s"),
    ("avg_fuel_ml_s", "fuel ml/s"),
    ("collisions", "collisions"),
    ("served_share", "served"),
    ("interventions_per_vehicle", "interventions/veh"),
)


def protocol_settings(protocol: str) -> tuple[dict[str, Any], float | None]:
    """``(overrides, duration_s)`` of a protocol: ``cold``, ``warm``, ``continuous:SECONDS``."""
    if protocol in PROTOCOLS:
        return dict(PROTOCOLS[protocol]), None
    name, _, seconds = protocol.partition(":")
    if name == "continuous":
        try:
            duration = float(seconds)
        except ValueError:
            duration = math.nan
        if math.isfinite(duration) and duration > 0:
            return {}, duration
    raise ValueError(
        f"unknown protocol {protocol!r}: expected one of {sorted(PROTOCOLS)} or continuous:SECONDS"
    )


def run_cell(
    policy: str, density: float, protocol: str, overrides: dict[str, Any], first_seed: int,
    count: int,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run ``count`` episodes of one policy in one density and protocol (in this process);
    return the config used and the records without their time series."""
    torch.set_num_threads(1)
    protocol_set, duration = protocol_settings(protocol)
    merged = protocol_overrides({**protocol_set, **overrides}, duration)
    run = set_up_run(policy, density, merged, overrides)  # default: this density's own policy
    records = run_episodes(run.team, count, first_seed, run.config)
    for record in records:
        record.pop("speed_series", None)
        record.pop("fuel_series", None)
    return run.config.as_dict(), records


def summarise(records: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and ci95 of every table key the records have."""
    keys = [k for k, _ in TABLE_KEYS]
    keys += ["throughput_veh_h", "queue_end_veh", "backlog_end_veh", "demand_veh_h"]
    mean, half = {}, {}
    for key in keys:
        if records and all(key in r for r in records):
            mean[key], half[key] = mean_ci95([float(r[key]) for r in records])
    return {"mean": mean, "ci95": half}


def compare_cells(cells: dict[str, dict[str, Any]]) -> None:
    """Add to every cell of one density and protocol its paired speed difference against the
    best rule of that density and protocol, and its share of the gap from ``sumo`` to the limit
    (``overpass``): 0 at ``sumo``, 1 at the limit (both must be among the cells)."""
    def speeds(policy: str) -> list[float]:
        return [r["avg_speed_mps"] for r in cells[policy]["episodes"]]

    rules = [p for p in RULES if p in cells]
    best = max(rules, key=lambda p: cells[p]["mean"]["avg_speed_mps"]) if rules else None
    if best is not None:
        cells[best]["best_rule"] = True
    for policy, cell in cells.items():
        if best is not None and policy != best:
            diff, half = paired_difference(speeds(policy), speeds(best))
            base = cells[best]["mean"]["avg_speed_mps"]
            cell["vs_best_rule"] = {"rule": best, "speed_diff_mps": diff, "ci95": half,
                                    "speed_ratio": cell["mean"]["avg_speed_mps"] / base}
        if FLOOR in cells and CEILING in cells:
            cell["gap_share"] = gap_share(
                cell["mean"]["avg_speed_mps"], cells[FLOOR]["mean"]["avg_speed_mps"],
                cells[CEILING]["mean"]["avg_speed_mps"],
            )


def verdict(group: dict[str, Any], label: str) -> str:
    """One line that says who wins a group (one density and protocol): row ``label`` against the
    best rule, by the paired speed difference's 95 % CI, and the limit beside it."""
    cells = group["cells"]
    if label not in cells:
        raise ValueError(f"no row {label!r} at {group['density']:g} ({group['protocol']})")
    row = cells[label]
    speed = row["mean"]["avg_speed_mps"]
    head = f"{group['density']:g} veh/h/lane, {group['protocol']}: {label} {speed:.2f} m/s"
    versus = row.get("vs_best_rule")
    if versus is None:
        return f"{head}: it is the best rule"
    diff, half = versus["speed_diff_mps"], versus["ci95"]
    rule = versus["rule"]
    if diff - half > 0:
        outcome = f"faster than the best rule, {rule}"
    elif diff + half < 0:
        outcome = f"slower than the best rule, {rule}"
    else:
        outcome = f"no difference from the best rule, {rule}, within the CI"
    line = (f"{head}, {outcome} ({cells[rule]['mean']['avg_speed_mps']:.2f} m/s; paired "
            f"difference {diff:+.2f} ± {half:.2f})")
    if CEILING in cells:
        line += f"; the limit {cells[CEILING]['mean']['avg_speed_mps']:.2f}"
    episodes = len(row["episodes"])
    if episodes < 30:
        plural = "s" if episodes != 1 else ""
        line += f". {episodes} episode{plural}: a demonstration, not a result"
    return line


def display_name(policy: str) -> str:
    """A policy's name in tables and plots: a checkpoint folder by its last component."""
    return Path(policy).name if "/" in policy else policy


def markdown_table(results: dict[str, Any]) -> str:
    """One Markdown table per density and protocol: ``mean ± ci95`` per metric, the paired speed
    difference against the best rule and each row's share of the gap from ``sumo`` to the limit
    (``overpass``: 0.00 at ``sumo``, 1.00 at the limit; ``–`` where either is missing)."""
    lines = [f"Seeds {results['seeds'][0]}..{results['seeds'][1]} "
             f"({results['episodes']} episodes per cell, the same for every policy); "
             "mean ± 95 % confidence interval. The last column is the share of the average-speed "
             f"gap from `{FLOOR}` (SUMO's drivers at the priority junction) to the limit "
             f"`{CEILING}` (the `accelerate` rule through a junction where no movement "
             "conflicts with another) that a row closes: 0 at "
             f"`{FLOOR}`, 1 at the limit.", ""]
    for group in results["groups"]:
        lines.append(f"### {group['density']:g} veh/h/lane, {group['protocol']}")
        lines.append("")
        header = ["policy", *[h for _, h in TABLE_KEYS], "vs best rule (m/s)", GAP_COLUMN]
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + " --- |" * len(header))
        for policy, cell in group["cells"].items():
            row = [display_name(policy)]
            for key, _ in TABLE_KEYS:
                if key in cell["mean"]:
                    row.append(f"{cell['mean'][key]:.2f} ± {cell['ci95'][key]:.2f}")
                else:
                    row.append("–")
            versus = cell.get("vs_best_rule")
            if versus:
                row.append(f"{versus['speed_diff_mps']:+.2f} ± {versus['ci95']:.2f} "
                           f"({versus['rule']})")
            else:
                row.append("best rule" if cell.get("best_rule") else "–")
            share = cell.get("gap_share")
            row.append(f"{share:.2f}" if share is not None and math.isfinite(share) else "–")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_speeds(results: dict[str, Any], path: Path) -> Path:
    """Bar chart of average speed (with its 95 % interval) per policy, one panel per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = results["groups"]
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 4), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        names = list(group["cells"])
        means = [group["cells"][n]["mean"]["avg_speed_mps"] for n in names]
        errors = [group["cells"][n]["ci95"]["avg_speed_mps"] for n in names]
        ax.bar([display_name(n) for n in names], means, yerr=errors, capsize=4,
               color=["tab:red" if n not in (*RULES, *REFERENCE_POLICIES) else "tab:gray"
                      for n in names])
        ax.set_title(f"{group['density']:g} veh/h/lane, {group['protocol']}")
        ax.set_ylabel("average speed (m/s)")
        ax.tick_params(axis="x", rotation=45)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


PROTOCOL_FIELDS = ("episode_steps", "warmup_steps", "step_length_s", "demand_duration_s",
                   "warmup_driver")
"""The configuration fields that make a protocol: a run made elsewhere (``--add``) joins the
cells of its density whose values of these are its own, whatever their protocol is called."""


def _flat(config: Mapping[str, Any]) -> dict[str, Any]:
    """A nested config (as :meth:`EnvConfig.as_dict` gives it) with the scenario's fields lifted
    to the top level, over the defaults, in this version's names (a file from before a field
    existed ran with its default, or as :func:`~sim_bridge.config.recorded_values` says)."""
    defaults = EnvConfig().as_dict()
    flat = {**config, **config.get("scenario", {})}
    return {**defaults, **defaults["scenario"], **(recorded_values(flat) if flat else {})}


def protocol_key(density: float, values: Mapping[str, Any]) -> tuple[float | str, ...]:
    """What two runs must share to be in one cell: the density and :data:`PROTOCOL_FIELDS` of
    flat config ``values`` (rounded: a demand computed as ``(steps + 1) * dt`` compares
    equal)."""
    return (round(float(density), 6), *(
        values[name] if isinstance(values[name], str) else round(float(values[name]), 6)
        for name in PROTOCOL_FIELDS))


def cell_values(protocol: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The flat config values of :data:`PROTOCOL_FIELDS` a cell of ``protocol`` runs with
    ``--set`` values ``overrides`` (what :func:`run_cell` builds, without building it)."""
    protocol_set, duration = protocol_settings(protocol)
    merged = protocol_overrides({**protocol_set, **overrides}, duration)
    return {name: value for name, value in {**_flat({}), **merged}.items()
            if name in PROTOCOL_FIELDS}


def describe_steps(values: Mapping[str, Any]) -> str:
    """``50 steps after 0 warm-up steps`` (with the step length and the demand's duration where
    they are not the defaults) of flat config ``values``."""
    defaults = _flat({})
    text = f"{values['episode_steps']} steps after {values['warmup_steps']} warm-up steps"
    if values["warmup_steps"]:
        text += f" driven by {values['warmup_driver']}"
    if values["step_length_s"] != defaults["step_length_s"]:
        text += f" of {values['step_length_s']:g} s"
    if values["demand_duration_s"] != defaults["demand_duration_s"]:
        text += f", demand for {values['demand_duration_s']:g} s"
    return text


def protocol_of(config: Mapping[str, Any]) -> str:
    """The protocol a run's nested config ran, as ``--protocols`` names it (``cold``, ``warm``
    or ``continuous:SECONDS``, the latter with ``warmup_steps=K`` where the warm-up is not the
    continuous protocol's own), and its steps: ``cold (200 steps after 0 warm-up steps)``."""
    values = _flat(config)
    steps, warmup = values["episode_steps"], values["warmup_steps"]
    detail = f"({describe_steps(values)})"
    if steps == EnvConfig().episode_steps:
        for name, overrides in PROTOCOLS.items():
            if overrides["warmup_steps"] == warmup:
                return f"{name} {detail}"
    name = f"continuous:{steps * values['step_length_s']:g}"
    if warmup != CONTINUOUS_WARMUP_STEPS:
        name += f" with warmup_steps={warmup}"
    return f"{name} {detail}"


@dataclass(frozen=True)
class AddedRun:
    """A run made elsewhere (``--add LABEL=FILE``): the label of its row, its file, its finished
    episodes' records (without their time series) and its nested config."""

    label: str
    path: Path
    records: list[dict[str, Any]]
    config: dict[str, Any]

    @property
    def density(self) -> float:
        return float(self.config["scenario"]["density_veh_h_lane"])

    @property
    def key(self) -> tuple[float | str, ...]:
        """Its :func:`protocol_key`."""
        return protocol_key(self.density, _flat(self.config))


def load_added_run(label_and_path: str) -> AddedRun:
    """``LABEL=FILE`` -> the stored run (``ValueError`` for anything but a cav-eval/cav-launch
    JSON with a finished episode)."""
    label, sep, path = label_and_path.partition("=")
    if not sep or not label or not path:
        raise ValueError(f"--add {label_and_path!r} is not LABEL=FILE")
    try:
        report = json.loads(Path(path).read_text())
        run = AddedRun(label, Path(path),
                       [r for r in report["episodes"] if "avg_speed_mps" in r], report["config"])
        _ = run.key  # the fields a cell is found by must be there
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(
            f"--add {label}: {path} is not a cav-eval/cav-launch JSON ({exc})"
        ) from None
    if not run.records:
        raise ValueError(f"--add {label}: {path} holds no finished episode")
    for record in run.records:
        record.pop("speed_series", None)
        record.pop("fuel_series", None)
    return run


def _seed_span(seeds: list[int]) -> str:
    """``900..901`` for consecutive seeds, else the list."""
    if seeds and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}..{seeds[-1]}"
    return str(seeds)


def place_added_runs(
    added: list[AddedRun], densities: list[float], protocols: list[str],
    overrides: Mapping[str, Any], policies: list[str], seed: int, episodes: int,
) -> dict[tuple[float, str], list[AddedRun]]:
    """The cells ``(density, protocol)`` each run made elsewhere joins: every cell of this run
    (``densities`` x ``protocols`` under ``--set`` ``overrides``) that runs its density and
    protocol (:func:`protocol_key`), whatever the protocol is called. Checked before any cell
    runs: a run that no cell runs (naming its protocol and the run's), one of other seeds than
    the cells' (``seed`` .. ``seed + episodes - 1``), a label that is a policy of the run and
    a label given twice in one cell raise ``ValueError`` (one label across densities is one
    row)."""
    cells = {(d, pr): cell_values(pr, overrides) for d in densities for pr in protocols}
    expected = list(range(seed, seed + episodes))
    placed: dict[tuple[float, str], list[AddedRun]] = {}
    for run in added:
        if run.label in policies:
            raise ValueError(f"--add {run.label}: row {run.label} is a policy of this run; give "
                             "the added run another label")
        where = [cell for cell, values in cells.items()
                 if protocol_key(cell[0], values) == run.key]
        for cell in where:  # one label may name one run per cell (a row across densities)
            if any(other.label == run.label for other in placed.get(cell, [])):
                raise ValueError(f"--add {run.label}: row {run.label} is added twice to the "
                                 f"cell {cell[0]:g} veh/h/lane {cell[1]}")
        if not where:
            ran = "; ".join(f"{d:g} veh/h/lane {pr} ({describe_steps(values)})"
                            for (d, pr), values in cells.items())
            raise ValueError(
                f"--add {run.label}: {run.path} ran {protocol_of(run.config)} at "
                f"{run.density:g} veh/h/lane, which no cell of this run runs ({ran}): its "
                "episodes are not the cells'; run a cell that matches it (--densities, "
                "--protocols, --set) or leave it out")
        seeds = [int(r.get("seed", -1)) for r in run.records]
        if seeds != expected:
            raise ValueError(f"--add {run.label}: {run.path}: its seeds {_seed_span(seeds)} are "
                             f"not the cells' {_seed_span(expected)} (--seed, --episodes)")
        for cell in where:
            placed.setdefault(cell, []).append(run)
    return placed


def reusable_cells(
    path: Path, seed: int, episodes: int, overrides: dict[str, Any]
) -> dict[tuple[str, float, str], tuple[dict[str, Any], list[dict[str, Any]]]]:
    """The cells of an earlier ``results.json`` run on the same seeds with the same ``--set``:
    ``(policy, density, protocol) -> (config, records)``. (They were measured by the code of
    that run: reuse them only while the environment is unchanged.)"""
    try:
        earlier = json.loads(Path(path).read_text())
        same = (earlier["seeds"] == [seed, seed + episodes - 1]
                and earlier["overrides"] == overrides)
        groups = earlier["groups"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"--reuse {path}: not a cav-compare results.json ({exc})") from None
    if not same:
        raise ValueError(f"--reuse {path}: other seeds or --set values than this run's")
    return {(policy, float(group["density"]), group["protocol"]): (cell["config"],
                                                                   cell["episodes"])
            for group in groups for policy, cell in group["cells"].items()}


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``cav-compare``."""
    parser = argparse.ArgumentParser(prog="cav-compare", description=__doc__.splitlines()[0])
    parser.add_argument("--policies",
                        default="default,accelerate,signal,sumo,overpass-sumo,overpass",
                        help="comma-separated policy names or checkpoint folders; the gap "
                             f"share needs {FLOOR} and {CEILING} (the limit) among them "
                             "(default: %(default)s)")
    parser.add_argument("--densities", default="150,300",
                        help="comma-separated veh/h/lane (default: %(default)s)")
    parser.add_argument("--protocols", default="warm",
                        help="comma-separated: cold, warm, continuous:SECONDS (default: "
                             "%(default)s)")
    parser.add_argument("--episodes", type=int, default=100,
                        help="episodes per cell, the same seeds for every policy (default: "
                             "%(default)s)")
    parser.add_argument("--seed", type=int, default=REPORT_FIRST,
                        help=f"first seed (default: {REPORT_FIRST:,}, the first held-out seed; "
                             "see cav_core.seeds)")
    parser.add_argument("--workers", type=int, default=2,
                        help="parallel processes (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("runs/compare"),
                        help="folder for results.json, table.md and speed.png (default: "
                             "%(default)s)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="environment config overrides for every cell (repeatable; "
                             "default: none)")
    parser.add_argument("--reuse", type=Path, default=None, metavar="RESULTS_JSON",
                        help="take the cells an earlier run of the same seeds and --set already "
                             "measured from its results.json; run only the others (and a "
                             "cell measured with another driver, junction or protocol than it "
                             "now runs with; default: none, every cell runs)")
    parser.add_argument("--add", action="append", default=[], metavar="LABEL=FILE",
                        help="a stored cav-launch/cav-eval JSON as row LABEL of the cells that "
                             "run its density and protocol, on their seeds; refused if no cell "
                             "does (repeatable; default: none)")
    parser.add_argument("--verdict", default="", metavar="LABEL",
                        help="after the table, say per group whether row LABEL beats the best "
                             "rule (by the paired difference's CI; default: none)")
    return parser


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        policies = [p for p in args.policies.split(",") if p]
        densities = parse_number_list(args.densities, "--densities", minimum=0.0)
        protocols = [p for p in args.protocols.split(",") if p]
        for protocol in protocols:
            protocol_settings(protocol)
        overrides = parse_overrides(args.set)
        added = [load_added_run(item) for item in args.add]
        if args.episodes < 1 or args.workers < 1 or not policies:
            raise ValueError("--episodes and --workers must be >= 1, and at least one policy "
                             "given")
        stream = check_evaluation_seeds(args.seed, args.episodes)
    except ValueError as exc:
        print(f"cav-compare: {exc}", file=sys.stderr)
        return 2
    try:  # the runs made elsewhere: where each goes, before any cell runs
        placed = place_added_runs(added, densities, protocols, overrides, policies, args.seed,
                                  args.episodes)
    except ValueError as exc:
        print(f"cav-compare: {exc}", file=sys.stderr)
        return 2
    if stream != "report":
        print(f"cav-compare: seeds {args.seed}.. are {stream} seeds, not held out",
              file=sys.stderr)
    blocks = seed_blocks(args.seed, args.episodes, args.workers)
    parts: dict[tuple[str, float, str], list[tuple[int, list[dict[str, Any]]]]] = {}
    configs: dict[tuple[str, float, str], dict[str, Any]] = {}
    if args.reuse is not None:
        try:
            reused = reusable_cells(args.reuse, args.seed, args.episodes, overrides)
        except ValueError as exc:
            print(f"cav-compare: {exc}", file=sys.stderr)
            return 2
        for key, (config, records) in reused.items():
            if key[0] in policies and key[1] in densities and key[2] in protocols:
                try:
                    stale = stale_reason(key[0], config)
                except ValueError as exc:
                    print(f"cav-compare: {exc}", file=sys.stderr)
                    return 2
                ran, wanted = _flat(config), cell_values(key[2], overrides)
                if stale is None and protocol_key(key[1], ran) != protocol_key(key[1], wanted):
                    stale = (f"it ran {describe_steps(ran)}, this run's cell runs "
                             f"{describe_steps(wanted)}")
                if stale is not None:
                    print(f"not reusing {key[0]} {key[1]:g} {key[2]} from {args.reuse}: "
                          f"{stale}", file=sys.stderr)
                    continue
                configs[key] = config
                parts[key] = [(args.seed, records)]
                print(f"reusing {key[0]} {key[1]:g} {key[2]} from {args.reuse}", file=sys.stderr)
    tasks = [(p, d, pr, first, count) for d in densities for pr in protocols for p in policies
             if (p, d, pr) not in parts for first, count in blocks]
    started = time.monotonic()
    with ProcessPoolExecutor(max(1, min(args.workers, len(tasks))),
                             mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_cell, p, d, pr, overrides, first, count): (p, d, pr, first)
                   for p, d, pr, first, count in tasks}
        for done, future in enumerate(as_completed(futures), 1):
            p, d, pr, first = futures[future]
            try:
                config, records = future.result()
            except ValueError as exc:
                print(f"cav-compare: {p} at {d:g} ({pr}): {exc}", file=sys.stderr)
                return 2
            configs[(p, d, pr)] = config
            parts.setdefault((p, d, pr), []).append((first, records))
            print(f"[{done}/{len(tasks)}] {p} {d:g} {pr} seeds {first}..: "
                  f"{time.monotonic() - started:.0f} s", file=sys.stderr, flush=True)
    groups = []
    for d in densities:
        for pr in protocols:
            cells: dict[str, dict[str, Any]] = {}
            for p in policies:
                records = [r for _, part in sorted(parts[(p, d, pr)], key=lambda x: x[0])
                           for r in part]
                cells[p] = {"config": configs[(p, d, pr)], **summarise(records),
                            "episodes": records}
            for run in placed.get((d, pr), []):
                cells[run.label] = {"config": run.config, **summarise(run.records),
                                    "episodes": run.records}
            compare_cells(cells)
            groups.append({"density": d, "protocol": pr, "cells": cells})
    results = {"seeds": [args.seed, args.seed + args.episodes - 1], "episodes": args.episodes,
               "overrides": overrides, "groups": groups}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, allow_nan=True))
    table = markdown_table(results)
    (args.out / "table.md").write_text(table + "\n")
    plot_speeds(results, args.out / "speed.png")
    print(table)
    if args.verdict:
        try:
            for group in groups:
                print(verdict(group, args.verdict))
        except ValueError as exc:
            print(f"cav-compare: --verdict: {exc}", file=sys.stderr)
            return 2
    print(f"wrote {args.out}/results.json, table.md, speed.png", file=sys.stderr)
    return 0



if __name__ == "__main__":
    raise SystemExit(main())
