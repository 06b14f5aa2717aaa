"""``cav-report methods``: the paper's comparison over methods, densities, observation modes and
training seeds, with the references beside it and the paper's own numbers quoted.

Every training run under ``--runs`` (a folder with ``config.json``, ``checkpoints/best`` and
``checkpoints/last``, as ``cav-train`` writes) is one seed of one cell ``(variant, density,
observation mode, checkpoint)``: each checkpoint of ``--checkpoints`` (default both ``best``, the
one the run selected on its selection seeds, and ``last``, where its budget ended) is evaluated
on the same held-out episodes (``--episodes`` from ``--seed``, protocol ``--protocol``) twice:
with the junction safety shield, and without it (``road_side=none``: the paper had no shield, so
its collision column only compares with that one). The references (``overpass``,
``overpass-sumo``, ``sumo``, ``signal``, ``accelerate``) run the same episodes once per density
(the policy-driven ``accelerate`` and ``overpass`` also without the shield; SUMO drives the other
three, which have none). Every row also gives its share of the average-speed gap from ``sumo``
to the limit ``overpass`` (the ``accelerate`` rule through a junction where no movement
conflicts with another: what CAVs could do with no conflicts at all), against the limit run the
same way (with the shield, or without it). Beside our speed (all vehicles on the road) stands
the other reading of the paper's (``avg_moving_speed_mps``: moving vehicles only, the stopped
ones left out).

A cell's figure is the mean over its seeds of each run's mean over the episodes, with the 95 %
confidence interval across seeds (Student's t; none with one seed); a reference's interval is
over the episodes. Each row names its seeds and its training budget (environment steps; the
paper's is 1.5 M), so a cell trained for less says so. With both checkpoints evaluated, every
run also gets a paired check, shield on and off: best minus last episode by episode (paired by
seed) in collisions, speed and episode reward, mean ± 95 % CI, and whether best is not worse
(it is worse with more collisions beyond the interval or a lower episode reward beyond it).

Every evaluation runs in the settings ``--set`` gives (runs and references alike); a run trained
with another ``initial_speed`` than the evaluation's (``rest`` unless ``--set`` says otherwise)
is refused, so that e.g. runs trained with ``--set initial_speed=random`` are evaluated with it.
Evaluations are cached beside each run (``<run>/eval/<tag>-<shield>.json`` for ``best``,
``<run>/eval/last-<tag>-<shield>.json`` for ``last``, with the digest of the checkpoint they
judged) and under ``--out/refs``, so the command can be re-run as runs are added; a cached
result from before a metric of the table existed is run again.

``--train`` first launches the runs of the grid ``--variants x --densities x --obs x --seeds`` that
``--runs`` does not hold yet (``--steps`` each, named ``<variant>-<obs>-d<density>-s<seed>``,
warm-started like the evaluation), one after another with ``--workers`` collectors.

Writes ``methods.md`` (the tables, one row per method and checkpoint, and the best-against-last
check), ``methods.json`` (every cell and run, and ``best_vs_last``), ``configs/`` (each run's
``config.json``), ``episode_<density>.png`` (speed and fuel over an episode per method: the
paper's figures 5-8), ``learning_<density>.png`` (training reward and collisions per episode,
mean and min-max band over seeds, as the paper's figure 4) and ``snapshot.png`` (a top-down view
of the junction under the best learned run); the figures use the ``best`` checkpoint (the first
of ``--checkpoints`` without it).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import multiprocessing as mp
import shutil
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

from cav_core.seeds import REPORT_FIRST, check_evaluation_seeds
from cav_nodes.policies import LIMIT_POLICY, TeamPolicy
from experiments.coordination import add_coordination_arguments, main_coordination
from experiments.curves import add_arguments as add_curves_arguments
from experiments.curves import main_curves
from experiments.evaluate import PROTOCOLS, evaluate_policy, stale_reason
from experiments.impairment import add_arguments as add_impairment_arguments
from experiments.impairment import main_impairment
from sim_bridge.config import EnvConfig, parse_number_list, parse_overrides
from sim_bridge.env import IntersectionEnv
from sim_bridge.report import nanmean_rows, plot_run
from sim_bridge.stats import gap_share, mean_ci95
from stack.run_setup import shield_load_spec
from training.config import PAPER_TRAINER_RECIPE, TrainConfig
from training.registry import METHOD_NAMES
from training.rollout import start_episode
from training.selection import kept_what_it_found
from training.train import train

matplotlib.use("Agg")

METHODS = METHOD_NAMES
"""Every training method of the registry (training.registry), in table order."""
REFERENCES = ("overpass", "overpass-sumo", "sumo", "signal", "accelerate")
SHIELDED_REFERENCES = ("overpass", "accelerate")
"""References a policy drives, which the shield applies to: run with and without it (SUMO drives
the others, which are the same either way)."""
FLOOR, CEILING = "sumo", LIMIT_POLICY
"""The gap a row's share is of: from SUMO's drivers at the priority junction to the limit."""
GAP_HEADER = "share of the sumo-to-limit gap"
METRICS = (
    ("avg_speed_mps", "speed m/s"),
    ("avg_moving_speed_mps", "moving speed m/s"),
    ("avg_fuel_ml_s", "fuel ml/s"),
    ("collisions", "collisions/ep"),
    ("mean_delay_s", "delay s"),
    ("throughput_veh_h", "throughput veh/h"),
)
DECIMALS = {"mean_delay_s": 1, "throughput_veh_h": 0}
"""Decimals of a table entry (2 unless given)."""
PAPER_ROWS: tuple[dict[str, Any], ...] = (
    {"label": "paper: modified QMIX", "density": 150.0, "avg_speed_mps": 13.52,
     "avg_fuel_ml_s": 2.06, "collisions": 0},
    {"label": "paper: original QMIX", "density": 150.0, "avg_speed_mps": 11.32,
     "avg_fuel_ml_s": 2.20, "collisions": 0},
    {"label": "paper: PPO", "density": 150.0, "avg_speed_mps": 10.48, "avg_fuel_ml_s": 2.27,
     "collisions": 4},
    {"label": "paper: modified QMIX", "density": 300.0, "avg_speed_mps": 12.61,
     "avg_fuel_ml_s": 1.82, "collisions": 4},
)
"""The paper's tables II and III, quoted (no shield; speed with the zero-speed stretches wiped
out; collisions as the paper counts them, per evaluation, unit not stated)."""
PAPER_BUDGET = 1_500_000
CHECKPOINTS = ("best", "last")
"""The checkpoints of a run that can be evaluated: ``best`` (the one the run selected on its
selection seeds) and ``last`` (where its budget ended)."""
PAIRED_KEYS = (("collisions", "collisions/ep"), ("avg_speed_mps", "speed m/s"),
               ("episode_reward", "episode reward"))
"""The per-episode figures of the paired best-against-last check."""
RECORD_KEYS = ("seed", *(key for key, _ in METRICS), "episode_reward")
"""What every episode record of a cached evaluation must hold to be reused."""


@dataclass(frozen=True)
class RunInfo:
    """One training run found under ``--runs``."""

    path: Path
    variant: str
    density: float
    obs: str
    seed: int
    budget: int
    """``--steps`` of the run."""
    trained: int
    """Environment steps of its last checkpoint."""
    initial_speed: str = "rest"
    """The ``initial_speed`` it was trained with (``rest`` where its config has none)."""

    @property
    def finished(self) -> bool:
        return self.trained >= self.budget

    @property
    def cell(self) -> tuple[str, float, str]:
        return self.variant, self.density, self.obs


def read_run(path: Path) -> RunInfo | None:
    """The run in ``path``, or ``None`` if it is not a ``cav-train`` run folder. A run still
    training (or stopped: its last checkpoint has fewer steps than its budget) is returned with
    :attr:`RunInfo.finished` false."""
    config_path, last = path / "config.json", path / "checkpoints" / "last" / "meta.json"
    if not (config_path.is_file() and last.is_file() and (path / "checkpoints" / "best").is_dir()):
        return None
    config = json.loads(config_path.read_text())
    train_config, env = config["train"], config["env"]
    trained = int(json.loads(last.read_text())["steps"])
    return RunInfo(path=path, variant=train_config["variant"],
                   density=float(train_config["density"]), obs=str(env.get("obs", "paper")),
                   seed=int(train_config["seed"]), budget=int(train_config["steps"]),
                   trained=trained, initial_speed=str(env.get("initial_speed", "rest")))


def discover_runs(runs_dir: Path) -> tuple[list[RunInfo], list[RunInfo]]:
    """The finished and the unfinished run folders directly under ``runs_dir``, in name order
    (the table holds the finished ones and names the others)."""
    found = [read_run(p) for p in sorted(runs_dir.iterdir()) if p.is_dir()]
    runs = [r for r in found if r is not None]
    return [r for r in runs if r.finished], [r for r in runs if not r.finished]


def check_initial_speed(runs: Sequence[RunInfo], extra: dict[str, Any] | None) -> None:
    """``ValueError`` naming the runs trained with another ``initial_speed`` than the
    evaluation's (``--set initial_speed=...``, ``rest`` unless given): a run is measured in its
    own setting, and one table holds one setting."""
    wanted = str((extra or {}).get("initial_speed", "rest"))
    wrong = [r for r in runs if r.initial_speed != wanted]
    if wrong:
        names = ", ".join(f"{r.path} (initial_speed={r.initial_speed})" for r in wrong)
        raise ValueError(f"run(s) {names} trained with another initial_speed than the "
                         f"evaluation's initial_speed={wanted}: pass --set initial_speed="
                         f"{wrong[0].initial_speed} (one table holds one setting)")


def parse_checkpoints(text: str) -> list[str]:
    """The checkpoints of ``--checkpoints`` (comma-separated, in order, each once);
    ``ValueError`` for an empty list or a name not in :data:`CHECKPOINTS`."""
    names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    bad = sorted(set(names) - set(CHECKPOINTS))
    if bad or not names:
        raise ValueError(f"--checkpoints {text!r} must name some of {', '.join(CHECKPOINTS)}")
    return names


def primary_checkpoint(checkpoints: Sequence[str]) -> str:
    """The checkpoint the figures use: ``best`` if evaluated, else the first one given."""
    return "best" if "best" in checkpoints else checkpoints[0]


# ---------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class EvalJob:
    """One evaluation: a policy, a density, with or without the shield, cached at ``cache``."""

    policy: str
    density: float
    shield: bool
    overrides: tuple[tuple[str, Any], ...]
    cache: Path


def policy_digest(policy: str) -> str | None:
    """SHA-1 of a checkpoint's weights file (``None`` for a named policy): what a cached
    evaluation was made with, so that a checkpoint rewritten since is evaluated again."""
    weights = Path(policy) / "model.safetensors"
    return hashlib.sha1(weights.read_bytes()).hexdigest() if weights.is_file() else None


def _cached(job: EvalJob) -> dict[str, Any] | None:
    """The cached result of ``job`` if it was made with the policy as it is now: the same
    weights, and the driver and junction the policy runs with now (a cached ``overpass`` from
    before the limit became policy-driven is run again), and if its records hold every key of
    :data:`RECORD_KEYS` (one from before ``avg_moving_speed_mps`` was recorded is run again)."""
    if not job.cache.is_file():
        return None
    result: dict[str, Any] = json.loads(job.cache.read_text())
    if result.get("policy_sha1") != policy_digest(job.policy):
        return None
    records = result.get("episodes")
    if not records or any(key not in r for r in records for key in RECORD_KEYS):
        return None  # from before a metric of the table (avg_moving_speed_mps, say) existed
    return result if stale_reason(job.policy, result.get("config", {})) is None else None


def _run_job(job: EvalJob, first_seed: int, episodes: int) -> dict[str, Any]:
    digest = policy_digest(job.policy)
    result = evaluate_policy(job.policy, job.density, dict(job.overrides), first_seed, episodes)
    result["policy_sha1"] = digest
    job.cache.parent.mkdir(parents=True, exist_ok=True)
    job.cache.write_text(json.dumps(result, allow_nan=False))
    return result


def run_jobs(jobs: list[EvalJob], first_seed: int, episodes: int, workers: int
             ) -> dict[Path, dict[str, Any]]:
    """Every job's result, from its cache when present, else run in ``workers`` spawned
    processes (libsumo holds one simulation per process)."""
    results: dict[Path, dict[str, Any]] = {}
    todo: list[EvalJob] = []
    twins: dict[Path, list[EvalJob]] = {}
    """Jobs that judge the same weights in the same scenario as one to run (a run's ``best``
    that is its ``last``): run once, cached under each name."""
    first_of: dict[tuple[Any, ...], EvalJob] = {}
    for job in jobs:
        cached = _cached(job)
        if cached is not None:
            results[job.cache] = cached
            continue
        same = (policy_digest(job.policy) or job.policy, job.density, job.overrides)
        if same in first_of:
            twins.setdefault(first_of[same].cache, []).append(job)
        else:
            first_of[same] = job
            todo.append(job)
    if not todo:
        return results
    started = time.monotonic()
    print(f"[methods] {len(todo)} evaluations of {episodes} episodes to run "
          f"({len(results)} cached)", file=sys.stderr, flush=True)
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(_run_job, job, first_seed, episodes): job for job in todo}
        for done, future in enumerate(as_completed(futures), start=1):
            job = futures[future]
            results[job.cache] = future.result()
            for twin in twins.get(job.cache, []):
                result = {**results[job.cache], "same_weights_as": job.policy}
                twin.cache.parent.mkdir(parents=True, exist_ok=True)
                twin.cache.write_text(json.dumps(result, allow_nan=False))
                results[twin.cache] = result
            print(f"[methods] {done}/{len(todo)} {job.policy} d{job.density:g} "
                  f"{'shield' if job.shield else 'no shield'} "
                  f"({time.monotonic() - started:.0f} s)", file=sys.stderr, flush=True)
    return results


def protocol_overrides_of(protocol: str) -> dict[str, Any]:
    """The config overrides of an episodic protocol (``cold``, ``warm``)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"--protocol {protocol!r} must be one of {sorted(PROTOCOLS)}")
    return dict(PROTOCOLS[protocol])


def run_key(path: str | Path, checkpoint: str, shield: bool) -> str:
    """The key of a run's evaluation in :func:`eval_jobs`' index."""
    return f"{path}|{checkpoint}|{shield}"


def run_cache_name(checkpoint: str, tag: str, shield: bool) -> str:
    """The cache file of a run's evaluation of ``checkpoint`` (in ``<run>/eval``):
    ``<tag>-<shield>.json`` for ``best`` (the name from before ``last`` was evaluated too),
    ``<checkpoint>-<tag>-<shield>.json`` for another."""
    name = f"{tag}-{'shield' if shield else 'noshield'}.json"
    return name if checkpoint == "best" else f"{checkpoint}-{name}"


def eval_jobs(runs: list[RunInfo], densities: list[float], protocol: str, out: Path,
              first_seed: int, episodes: int, extra: dict[str, Any] | None = None,
              checkpoints: Sequence[str] = CHECKPOINTS
              ) -> tuple[list[EvalJob], dict[str, EvalJob]]:
    """The evaluations of every run's ``checkpoints`` (shield on and off) and of the references
    per density, under the protocol's overrides and ``extra`` (``--set``); the second value maps
    :func:`run_key` (``run path|checkpoint|shield``) and ``reference|density|shield`` to its
    job. A cache file's name says the checkpoint (:func:`run_cache_name`), the protocol, the
    seeds and (a digest of) the extra overrides."""
    base = {**protocol_overrides_of(protocol), **(extra or {})}
    tag = f"{protocol}-s{first_seed}x{episodes}"
    if extra:
        digest = hashlib.sha1(json.dumps(sorted(extra.items())).encode()).hexdigest()[:8]
        tag += f"-set{digest}"
    jobs: list[EvalJob] = []
    index: dict[str, EvalJob] = {}
    for run in runs:
        for checkpoint in checkpoints:
            for shield in (True, False):
                overrides = {**base, "obs": run.obs, "road_side": "zones" if shield else "none"}
                job = EvalJob(str(run.path / "checkpoints" / checkpoint), run.density, shield,
                              tuple(sorted(overrides.items())),
                              run.path / "eval" / run_cache_name(checkpoint, tag, shield))
                jobs.append(job)
                index[run_key(run.path, checkpoint, shield)] = job
    for density in densities:
        for policy in REFERENCES:
            for shield in (True, False) if policy in SHIELDED_REFERENCES else (True,):
                overrides = {**base} if shield else {**base, "road_side": "none"}
                name = f"{policy}-d{density:g}-{tag}-{'shield' if shield else 'noshield'}.json"
                job = EvalJob(policy, density, shield, tuple(sorted(overrides.items())),
                              out / "refs" / name)
                jobs.append(job)
                index[f"{policy}|{density:g}|{shield}"] = job
    return jobs, index


# ---------------------------------------------------------------------- aggregation
def episode_means(result: dict[str, Any]) -> dict[str, float]:
    """Each metric's mean over an evaluation's episodes."""
    records = result["episodes"]
    return {key: float(np.mean([r[key] for r in records])) for key, _ in METRICS}


def best_not_worse(collisions: dict[str, float], reward: dict[str, float]) -> bool:
    """The verdict of a paired best-minus-last check (each ``{"mean", "ci95"}`` of the
    per-episode differences): best is worse if it has more collisions beyond the 95 % CI or a
    lower episode reward beyond it (:func:`training.selection.kept_what_it_found`)."""
    return kept_what_it_found((collisions["mean"], collisions["ci95"]),
                              (reward["mean"], reward["ci95"]))


def paired_best_minus_last(best: list[dict[str, Any]], last: list[dict[str, Any]]
                           ) -> dict[str, Any]:
    """Best minus last on the same held-out episodes (records paired by their ``seed``): per
    figure of :data:`PAIRED_KEYS`, the mean and 95 % CI half-width of the per-episode
    differences, the number of ``episodes`` paired, and the verdict ``best_not_worse``
    (:func:`best_not_worse`). ``ValueError`` if no seed is in both."""
    by_seed = {int(r["seed"]): r for r in last}
    pairs = [(r, by_seed[int(r["seed"])]) for r in sorted(best, key=lambda r: int(r["seed"]))
             if int(r["seed"]) in by_seed]
    if not pairs:
        raise ValueError("best and last were evaluated on no common episode")
    out: dict[str, Any] = {"episodes": len(pairs)}
    for key, _ in PAIRED_KEYS:
        mean, half = mean_ci95([float(b[key]) - float(a[key]) for b, a in pairs])
        out[key] = {"mean": mean, "ci95": half}
    out["best_not_worse"] = best_not_worse(out["collisions"], out["episode_reward"])
    return out


def aggregate(runs: list[RunInfo], results: dict[Path, dict[str, Any]],
              index: dict[str, EvalJob], densities: list[float],
              checkpoints: Sequence[str] = CHECKPOINTS) -> dict[str, Any]:
    """Cells (across seeds, one per checkpoint) and references (across episodes), shield on
    and off; with both ``best`` and ``last`` evaluated, the paired best-minus-last check of every
    run (``best_vs_last``, and ``best_minus_last`` in its entries of the ``best`` cells)."""
    cells: list[dict[str, Any]] = []
    best_vs_last: list[dict[str, Any]] = []
    paired = "best" in checkpoints and "last" in checkpoints
    keys = sorted({r.cell for r in runs}, key=lambda c: (c[1], c[2], METHODS.index(c[0])
                                                         if c[0] in METHODS else 99))
    for variant, density, obs in keys:
        members = sorted((r for r in runs if r.cell == (variant, density, obs)),
                         key=lambda r: r.seed)
        for checkpoint in checkpoints:
            for shield in (True, False):
                per_run = [episode_means(results[index[run_key(r.path, checkpoint,
                                                               shield)].cache])
                           for r in members]
                figures = {}
                for key, _ in METRICS:
                    values = [m[key] for m in per_run]
                    mean, half = mean_ci95(values)
                    figures[key] = {"mean": mean, "ci95": half if len(values) > 1 else None}
                entries = [{"path": str(r.path), "seed": r.seed, "steps": r.trained, **m}
                           for r, m in zip(members, per_run, strict=True)]
                if paired and checkpoint == "best":
                    for run, entry in zip(members, entries, strict=True):
                        check = paired_best_minus_last(
                            results[index[run_key(run.path, "best", shield)].cache]["episodes"],
                            results[index[run_key(run.path, "last", shield)].cache]["episodes"])
                        entry["best_minus_last"] = check
                        best_vs_last.append({"path": str(run.path), "variant": variant,
                                             "density": density, "obs": obs, "seed": run.seed,
                                             "shield": shield, **check})
                cells.append({
                    "variant": variant, "density": density, "obs": obs,
                    "checkpoint": checkpoint, "shield": shield,
                    "seeds": [r.seed for r in members],
                    "budget_steps": [r.trained for r in members],
                    "figures": figures, "runs": entries,
                })
    references: list[dict[str, Any]] = []
    for density in densities:
        for policy in REFERENCES:
            for shield in (True, False):
                job = index.get(f"{policy}|{density:g}|{shield}") or index[
                    f"{policy}|{density:g}|True"]
                records = results[job.cache]["episodes"]
                figures = {}
                for key, _ in METRICS:
                    mean, half = mean_ci95([float(r[key]) for r in records])
                    figures[key] = {"mean": mean, "ci95": half}
                references.append({"policy": policy, "density": density, "shield": shield,
                                   "episodes": len(records), "figures": figures})
    add_gap_shares(cells, references)
    return {"cells": cells, "references": references, "best_vs_last": best_vs_last}


def add_gap_shares(cells: list[dict[str, Any]], references: list[dict[str, Any]]) -> None:
    """Give every cell and reference its ``gap_share``: the share of the average-speed gap from
    ``sumo`` to the limit (``overpass``) of its density that its mean speed closes, the limit
    run the same way (shield on or off); ``None`` where the gap is empty or a reference is
    missing (JSON has no NaN)."""
    speed = {(r["policy"], r["density"], r["shield"]): r["figures"]["avg_speed_mps"]["mean"]
             for r in references}
    for row in (*cells, *references):
        key = (row["density"], row["shield"])
        floor, ceiling = speed.get((FLOOR, *key)), speed.get((CEILING, *key))
        share = (math.nan if floor is None or ceiling is None else
                 gap_share(row["figures"]["avg_speed_mps"]["mean"], floor, ceiling))
        row["gap_share"] = share if math.isfinite(share) else None


def _share_text(row: dict[str, Any] | None) -> str:
    """A row's gap share in a table (``-`` where it has none)."""
    share = None if row is None else row.get("gap_share")
    return "-" if share is None else f"{share:.2f}"


def _budget(steps: list[int]) -> str:
    low, high = min(steps), max(steps)
    text = f"{low / 1000:g}k" if low == high else f"{low / 1000:g}k-{high / 1000:g}k"
    return text + ("" if low >= PAPER_BUDGET else " (paper 1.5M)")


def _cell_text(figure: dict[str, Any], key: str) -> str:
    mean, half, places = figure["mean"], figure["ci95"], DECIMALS.get(key, 2)
    if half is None or not math.isfinite(half):
        return f"{mean:.{places}f}"
    return f"{mean:.{places}f} ± {half:.{places}f}"


def summary_table(summary: dict[str, Any], densities: list[float]) -> list[str]:
    """One compact table of the headline figures: per density, speed with the shield and its
    share of the sumo-to-limit gap, speed and moving speed without the shield, and collisions
    and fuel without it (the paper's columns), each learned row (one per checkpoint) over its
    seeds."""
    columns = [(d, shield, key) for d in densities
               for shield, key in ((True, "avg_speed_mps"), (True, "gap_share"),
                                   (False, "avg_speed_mps"), (False, "avg_moving_speed_mps"),
                                   (False, "collisions"), (False, "avg_fuel_ml_s"))]
    names = {"avg_speed_mps": "speed", "avg_moving_speed_mps": "moving speed",
             "gap_share": GAP_HEADER, "collisions": "collisions/ep", "avg_fuel_ml_s": "fuel"}

    def text(row: dict[str, Any] | None, key: str) -> str:
        if key == "gap_share":
            return _share_text(row)
        return _cell_text(row["figures"][key], key) if row else "-"

    header = "| policy | seeds | " + " | ".join(
        f"{d:g}: {names[k]}{'' if shield else ' (no shield)'}" for d, shield, k in columns) + " |"
    lines = ["## Summary", "", header, "|" + " --- |" * (2 + len(columns))]

    def find(rows: list[dict[str, Any]], density: float, shield: bool, **match: Any
             ) -> dict[str, Any] | None:
        for row in rows:
            if row["density"] == density and row["shield"] == shield and all(
                    row[k] == v for k, v in match.items()):
                return row
        return None

    for policy in REFERENCES:
        values = []
        for density, shield, key in columns:
            row = find(summary["references"], density, shield, policy=policy)
            values.append(text(row, key))
        lines.append(f"| `{policy}` (reference) | - | " + " | ".join(values) + " |")
    order = list(dict.fromkeys(c["checkpoint"] for c in summary["cells"]))
    learned = sorted({(c["variant"], c["obs"], c["checkpoint"]) for c in summary["cells"]},
                     key=lambda k: (k[1], METHODS.index(k[0]) if k[0] in METHODS else 99,
                                    order.index(k[2])))
    for variant, obs, checkpoint in learned:
        values, seeds = [], set()
        for density, shield, key in columns:
            row = find(summary["cells"], density, shield, variant=variant, obs=obs,
                       checkpoint=checkpoint)
            values.append(text(row, key))
            if row:
                seeds.add(len(row["seeds"]))
        count = "/".join(str(n) for n in sorted(seeds))
        lines.append(f"| `{variant}` ({obs}, {checkpoint}) | {count} | " + " | ".join(values)
                     + " |")
    for label in dict.fromkeys(row["label"] for row in PAPER_ROWS):
        values = []
        for density, shield, key in columns:
            quoted = [r for r in PAPER_ROWS if r["label"] == label and r["density"] == density]
            values.append(f"{quoted[0][key]:g}" if quoted and not shield and key in quoted[0]
                          else "-")
        lines.append(f"| {label} (quoted) | 3 | " + " | ".join(values) + " |")
    return lines


def markdown(summary: dict[str, Any], densities: list[float], protocol: str, first_seed: int,
             episodes: int) -> str:
    """``methods.md``: per density, one table with the shield and one without."""
    lines = [
        "# Methods compared: the paper's table, reproduced over seeds",
        "",
        f"Every row runs the same {episodes} held-out episodes (seeds {first_seed}-"
        f"{first_seed + episodes - 1}, protocol `{protocol}`). A learned row: mean over its "
        "training seeds of each run's mean over the episodes, ± the 95 % CI across seeds (no "
        "interval with one seed), one row per checkpoint evaluated (`best`: the one each run "
        "selected; `last`: where its budget ended). A reference row: mean ± 95 % CI over the "
        "episodes. The budget column gives each run's environment steps. Quoted rows are the "
        "paper's own numbers (no shield; its speed leaves out zero-speed stretches); our "
        "speed is over all vehicles on the road, the moving speed over the moving ones only "
        "(the other reading of the paper's). The "
        f"{GAP_HEADER}: the share of the average-speed gap from `{FLOOR}` (SUMO's drivers at the "
        f"priority junction) to the limit `{CEILING}` (the `accelerate` rule through a junction "
        "where no movement conflicts with another) that a row's mean speed closes, 0 at "
        f"`{FLOOR}` and 1 at the limit, run the same way (with the shield or without it).",
        "",
    ]
    lines += [*summary_table(summary, densities), ""]
    header = ("| policy | obs | seeds | budget | " + " | ".join(h for _, h in METRICS)
              + f" | {GAP_HEADER} |")
    rule = "|" + " --- |" * (5 + len(METRICS))
    for density in densities:
        for shield in (True, False):
            lines += [f"## {density:g} veh/h/lane, {'with' if shield else 'without'} the "
                      "safety shield", "", header, rule]
            for ref in summary["references"]:
                if ref["density"] == density and ref["shield"] == shield:
                    values = " | ".join(_cell_text(ref["figures"][k], k) for k, _ in METRICS)
                    lines.append(f"| `{ref['policy']}` (reference) | - | - | - | {values} | "
                                 f"{_share_text(ref)} |")
            for cell in summary["cells"]:
                if cell["density"] == density and cell["shield"] == shield:
                    values = " | ".join(_cell_text(cell["figures"][k], k) for k, _ in METRICS)
                    lines.append(f"| `{cell['variant']}` ({cell['checkpoint']}) | {cell['obs']} | "
                                 f"{len(cell['seeds'])} | {_budget(cell['budget_steps'])} | "
                                 f"{values} | {_share_text(cell)} |")
            if not shield:
                for row in PAPER_ROWS:
                    if row["density"] == density:
                        values = " | ".join(
                            f"{row[k]:g}" if k in row else "-" for k, _ in METRICS)
                        lines.append(f"| {row['label']} (quoted) | paper | 3 | 1.5M | {values} "
                                     "| - |")
            lines.append("")
    lines += best_vs_last_section(summary.get("best_vs_last", []), episodes)
    return "\n".join(lines)


def best_vs_last_section(checks: list[dict[str, Any]], episodes: int) -> list[str]:
    """The markdown of the paired best-against-last check: per run and shield setting, the
    differences best - last and the verdict (nothing without checks)."""
    if not checks:
        return []
    lines = [
        "## Best against last checkpoint",
        "",
        f"Each run's `best` checkpoint minus its `last` one on the same {episodes} held-out "
        "episodes (paired by seed), mean ± 95 % CI of the per-episode differences. Best is "
        "worse if it has more collisions beyond the interval or a lower episode reward beyond "
        "it.",
        "",
        "| run | shield | " + " | ".join(f"{h} (best - last)" for _, h in PAIRED_KEYS)
        + " | best not worse |",
        "|" + " --- |" * (3 + len(PAIRED_KEYS)),
    ]
    for check in checks:
        values = " | ".join(_cell_text(check[k], k) for k, _ in PAIRED_KEYS)
        lines.append(f"| {Path(check['path']).name} | {'with' if check['shield'] else 'without'} "
                     f"| {values} | {'yes' if check['best_not_worse'] else 'no'} |")
    worse = [f"{Path(c['path']).name} ({'with' if c['shield'] else 'without'} the shield)"
             for c in checks if not c["best_not_worse"]]
    lines += ["", "Best worse than last: " + (", ".join(worse) if worse else "none") + ".", ""]
    return lines


# ---------------------------------------------------------------------- figures
def _save(fig: Any, path: Path) -> Path:
    """Lay out, write and close a figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _label(cell: dict[str, Any]) -> str:
    return f"{cell['variant']} ({cell['obs']})"


def plot_episodes(summary: dict[str, Any], results: dict[Path, dict[str, Any]],
                  index: dict[str, EvalJob], density: float, path: Path,
                  step_length_s: float = 0.1, checkpoint: str = "best") -> Path:
    """Speed and fuel of all vehicles over an episode (mean over episodes, then over seeds),
    one line per method (shield on, its ``checkpoint``) and per reference: the paper's figures
    5-8."""
    import matplotlib.pyplot as plt

    fig, (ax_speed, ax_fuel) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    lines: list[tuple[str, list[Any], list[Any], str]] = []
    for policy in REFERENCES:
        result = results[index[f"{policy}|{density:g}|True"].cache]
        lines.append((policy, result["speed_series"], result["fuel_series"], "--"))
    for cell in summary["cells"]:
        if cell["density"] != density or not cell["shield"] or cell["checkpoint"] != checkpoint:
            continue
        per_run = [results[index[run_key(r["path"], checkpoint, True)].cache]
                   for r in cell["runs"]]
        speed = nanmean_rows([r["speed_series"] for r in per_run]).tolist()
        fuel = nanmean_rows([r["fuel_series"] for r in per_run]).tolist()
        lines.append((_label(cell), speed, fuel, "-" if cell["obs"] == "paper" else ":"))
    colours = [plt.get_cmap("tab20")(i) for i in range(20)]
    for k, (label, speed, fuel, style) in enumerate(lines):
        t = np.arange(1, len(speed) + 1) * step_length_s
        colour = colours[k % len(colours)]
        ax_speed.plot(t, [math.nan if v is None else v for v in speed], style, label=label,
                      color=colour)
        ax_fuel.plot(t, [math.nan if v is None else v for v in fuel], style, label=label,
                     color=colour)
    ax_speed.set_ylabel("mean speed (m/s)")
    ax_fuel.set_ylabel("mean fuel (ml/s)")
    ax_fuel.set_xlabel("time in episode (s)")
    for ax in (ax_speed, ax_fuel):
        ax.grid(alpha=0.3)
    ax_speed.legend(fontsize=7, ncol=2)
    fig.suptitle(f"All vehicles, {density:g} veh/h/lane, with the shield, {checkpoint} "
                 "checkpoints (mean over episodes and seeds)")
    return _save(fig, path)


def learning_curve(run: RunInfo, window: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(env_steps, episode_reward, collisions)`` of a run's training episodes, each a rolling
    mean over ``window`` episodes (the exploration episodes the paper's figure 4 plots)."""
    with (run.path / "metrics.csv").open(newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("episode_reward", "") != ""]
    steps = np.array([float(r["env_steps"]) for r in rows])
    kernel = np.ones(window) / window

    def rolling(key: str) -> np.ndarray:
        values = np.array([float(r[key]) for r in rows])
        if len(values) < window:
            return values
        return np.concatenate([np.cumsum(values[:window - 1]) / np.arange(1, window),
                               np.convolve(values, kernel, mode="valid")])

    return steps, rolling("episode_reward"), rolling("collisions")


def plot_learning(summary: dict[str, Any], runs: list[RunInfo], density: float,
                  path: Path, checkpoint: str = "best") -> Path:
    """Training episode reward and collisions per episode over training, per method: the mean
    over seeds and the min-max band (the paper's figure 4 and its shading); one line per cell
    (the cells of ``checkpoint``: training is the same for every checkpoint)."""
    import matplotlib.pyplot as plt

    fig, (ax_reward, ax_collisions) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for cell in summary["cells"]:
        if cell["density"] != density or not cell["shield"] or cell["checkpoint"] != checkpoint:
            continue
        curves = [learning_curve(r) for r in runs if r.cell == (cell["variant"], density,
                                                                 cell["obs"])]
        length = min(len(steps) for steps, _, _ in curves)
        if length == 0:
            continue
        steps = curves[0][0][:length]
        for ax, part in ((ax_reward, 1), (ax_collisions, 2)):
            values = np.stack([curve[part][:length] for curve in curves])
            line, = ax.plot(steps, values.mean(axis=0), label=_label(cell),
                            linestyle="-" if cell["obs"] == "paper" else ":")
            ax.fill_between(steps, values.min(axis=0), values.max(axis=0), alpha=0.15,
                            color=line.get_color())
    ax_reward.set_ylabel("episode reward (training)")
    ax_collisions.set_ylabel("collisions per episode")
    ax_collisions.set_xlabel("environment steps")
    for ax in (ax_reward, ax_collisions):
        ax.grid(alpha=0.3)
    ax_reward.legend(fontsize=7, ncol=2)
    fig.suptitle(f"Training, {density:g} veh/h/lane, with the shield: rolling mean over 10 "
                 "episodes, mean and min-max over seeds")
    return _save(fig, path)


def plot_snapshot(checkpoint: Path, density: float, obs: str, protocol: str, seed: int,
                  path: Path, extra: dict[str, Any] | None = None, at_step: int = 120) -> Path:
    """A top-down view of the junction ``at_step`` steps into held-out episode ``seed`` under
    ``checkpoint`` (with the shield; the last step if the episode is shorter), beside that
    episode's speed and fuel."""
    config = EnvConfig.from_kwargs(density=density, obs=obs,
                                   **{**protocol_overrides_of(protocol), **(extra or {})})
    env = IntersectionEnv(config)
    try:
        team = TeamPolicy.build(str(checkpoint), spec=shield_load_spec(str(checkpoint), env.spec))
        start_episode(env, team, seed)
        snapshot: list[dict[str, Any]] = []
        done, step, shown_at = False, 0, 0
        while not done:
            _, terminated, info = env.step(team.act(env.get_obs(), env.get_avail_actions(),
                                                    env.holders))
            step += 1
            done = terminated or info["truncated"]
            if step == at_step or (done and not snapshot):
                holders = set(env.holders)
                snapshot = [{"id": v, "cav": v in holders, **env.sumo.pose(v)}
                            for v in env.vehicle_ids]
                shown_at = step
        record = {"speed_series": env.metrics.speed_series,
                  "fuel_series": env.metrics.fuel_series}
        net = env.files.net
    finally:
        env.close()
    return plot_run([record], snapshot, net, path,
                    title=f"{checkpoint.parent.parent.name}, seed {seed}",
                    snapshot_time_s=shown_at * config.step_length_s)


# ---------------------------------------------------------------------- training the grid
def run_name(variant: str, obs: str, density: float, seed: int) -> str:
    return f"{variant}-{obs}-d{density:g}-s{seed}"


def grid_config(out: Path, variant: str, density: float, obs: str, seed: int, steps: int,
                workers: int, settings: dict[str, Any], ray: str | None) -> TrainConfig:
    """The :class:`TrainConfig` of one run of the grid: the paper's replay recipe
    (:data:`~training.config.PAPER_TRAINER_RECIPE`), evaluations every 50 episodes on 5
    selection seeds, exploration of the value methods annealed over a third of a short budget
    (the paper's 100,000 steps otherwise), the evaluation's scenario (``settings``)."""
    return TrainConfig(variant=variant, density=density, seed=seed, steps=steps,
                       workers=workers, eval_every_episodes=50, eval_episodes=5,
                       batch_size=PAPER_TRAINER_RECIPE["batch_size"],
                       episodes_per_update=PAPER_TRAINER_RECIPE["episodes_per_update"],
                       epsilon_anneal_steps=min(100_000, max(1, steps // 3)), out=str(out),
                       overwrite=True, env={**settings, "obs": obs}, ray=ray)


def train_grid(runs_dir: Path, variants: list[str], densities: list[float], obs_modes: list[str],
               seeds: list[int], steps: int, workers: int, protocol: str,
               extra: dict[str, Any] | None = None, ray: str | None = None) -> None:
    """Train every run of the grid that ``runs_dir`` does not hold finished (one at a time),
    in the evaluation's scenario (the protocol's warm-up, ``extra``); a stopped run (its
    resumable state kept) is resumed, not restarted. ``ray``: each run's collectors are Ray
    actors (``cav-train --ray``)."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    settings = {**protocol_overrides_of(protocol), **(extra or {})}
    for density in densities:
        for seed in seeds:
            for obs in obs_modes:
                for variant in variants:
                    out = runs_dir / run_name(variant, obs, density, seed)
                    found = read_run(out)
                    if found is not None and found.finished:
                        continue
                    config = grid_config(out, variant, density, obs, seed, steps, workers,
                                         settings, ray)
                    if (out / "state" / "state.json").is_file():
                        config.resume, config.overwrite = str(out), False
                    print(f"[methods] training {out.name} ({steps:,} steps"
                          f"{', resumed' if config.resume else ''})", file=sys.stderr,
                          flush=True)
                    code = train(config)
                    if code != 0:
                        raise RuntimeError(f"training {out} stopped (exit code {code}); run the "
                                           "same command again to resume it")


# ---------------------------------------------------------------------- entry point
def build_parser() -> argparse.ArgumentParser:
    """The command line of ``cav-report`` and its subcommands."""
    parser = argparse.ArgumentParser(
        prog="cav-report", description="Reports: the method table over methods, densities, "
        "observation modes and training seeds (methods), runs side by side (curves), "
        "learned policies across training seeds against the rules (coordination), and "
        "real-time runs under delay and loss (impairment).")
    sub = parser.add_subparsers(dest="report", required=True)
    add_impairment_arguments(sub.add_parser(
        "impairment", help="real-time runs over delay and loss settings (experiments.impairment)"))
    add_curves_arguments(sub.add_parser(
        "curves", help="runs side by side: learning curves, wall time, final checkpoints on "
                       "held-out seeds (experiments.curves)"))
    add_coordination_arguments(sub.add_parser(
        "coordination", help="learned policies across training seeds against the rules, and "
                             "the bars the shipped seed must pass (experiments.coordination)"))
    methods = sub.add_parser("methods", help="the method table over seeds, best and last "
                             "checkpoints, with a paired best-against-last check and the "
                             "moving-speed column (see the module doc)")
    methods.add_argument("--runs", type=Path, required=True,
                         help="folder of training runs (required)")
    methods.add_argument("--out", type=Path, required=True,
                         help="folder for methods.md, methods.json, configs/ and the PNGs "
                              "(required)")
    methods.add_argument("--episodes", type=int, default=100,
                         help="held-out episodes per evaluation (default: %(default)s)")
    methods.add_argument("--seed", type=int, default=REPORT_FIRST,
                         help=f"first held-out episode seed (default: {REPORT_FIRST:,}: the "
                              "report stream of cav_core.seeds, which no run trains or selects "
                              "on)")
    methods.add_argument("--protocol", default="warm",
                         help="cold or warm (default: %(default)s)")
    methods.add_argument("--checkpoints", default=",".join(CHECKPOINTS),
                         help="comma-separated checkpoints of every run to evaluate, each its "
                              "own table row: best (the run's selected one), last (where its "
                              "budget ended); with both, a paired best-minus-last check of "
                              "every run (default: %(default)s)")
    methods.add_argument("--workers", type=int, default=2,
                         help="parallel evaluation processes, and collectors of a run trained "
                              "with --train (default: %(default)s)")
    methods.add_argument("--train", action="store_true", help="train the missing grid runs first")
    methods.add_argument("--variants", default=",".join(METHODS),
                         help="comma-separated methods of the grid --train fills (default: "
                              "%(default)s)")
    methods.add_argument("--densities", default="150,300",
                         help="comma-separated veh/h/lane of the grid (default: %(default)s)")
    methods.add_argument("--obs", default="paper,v2x",
                         help="comma-separated observation modes of the grid: paper, v2x "
                              "(default: %(default)s)")
    methods.add_argument("--seeds", default="0,1,2",
                         help="comma-separated training seeds of the grid (default: "
                              "%(default)s)")
    methods.add_argument("--steps", type=int, default=PAPER_BUDGET,
                         help=f"budget of a new run, environment steps (default: "
                              f"{PAPER_BUDGET:,}, the paper's)")
    methods.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                         help="with --train: the runs' collectors as Ray actors (a local Ray "
                              "instance, or the cluster at ADDRESS; default: no Ray)")
    methods.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                         help="environment override of every evaluation, runs and references "
                              "alike (and new run; repeatable; a run trained with another "
                              "initial_speed is refused: pass --set initial_speed=random for "
                              "runs trained so; default: none)")
    return parser


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.report == "impairment":
        return main_impairment(args)
    if args.report == "curves":
        return main_curves(args)
    if args.report == "coordination":
        return main_coordination(args)
    try:
        if args.episodes < 1 or args.workers < 1 or args.steps < 1:
            raise ValueError("--episodes, --workers and --steps must be >= 1")
        check_evaluation_seeds(args.seed, args.episodes, report=True)
        protocol_overrides_of(args.protocol)
        checkpoints = parse_checkpoints(args.checkpoints)
        variants = [v for v in args.variants.split(",") if v]
        unknown = sorted(set(variants) - set(METHODS))
        if unknown:
            raise ValueError(f"--variants {unknown} are not among {METHODS}")
        obs_modes = [o for o in args.obs.split(",") if o]
        bad_obs = sorted(set(obs_modes) - {"paper", "v2x"})
        if bad_obs:
            raise ValueError(f"--obs {bad_obs} must be paper or v2x")
        densities = parse_number_list(args.densities, "--densities", minimum=0.0)
        seeds = [int(s) for s in args.seeds.split(",") if s]
        if not args.train and not args.runs.is_dir():
            raise ValueError(f"--runs {args.runs} is not a folder")
        extra = parse_overrides(args.set)
        if {"obs", "road_side", "safety_shield", "conflict_model", "density"} & set(extra):
            raise ValueError("--set obs, road_side and density are the table's own axes")
        EnvConfig.from_kwargs(**extra)  # unknown or bad values, named
        if args.train and args.runs.is_dir():  # before hours of training, not after
            check_initial_speed(discover_runs(args.runs)[0], extra)
    except ValueError as exc:
        print(f"cav-report: {exc}", file=sys.stderr)
        return 2
    if args.train:
        train_grid(args.runs, variants, densities, obs_modes, seeds, args.steps, args.workers,
                   args.protocol, extra, args.ray)
    runs, unfinished = discover_runs(args.runs)
    try:
        check_initial_speed(runs, extra)
    except ValueError as exc:
        print(f"cav-report: {exc}", file=sys.stderr)
        return 2
    for run in unfinished:
        print(f"cav-report: left out {run.path.name}: trained {run.trained:,} of its "
              f"{run.budget:,} steps (resume it with cav-train --resume {run.path})",
              file=sys.stderr)
    if not runs:
        print(f"cav-report: no finished training run under {args.runs}", file=sys.stderr)
        return 1
    densities = sorted({r.density for r in runs})
    args.out.mkdir(parents=True, exist_ok=True)
    jobs, index = eval_jobs(runs, densities, args.protocol, args.out, args.seed, args.episodes,
                            extra, checkpoints)
    results = run_jobs(jobs, args.seed, args.episodes, args.workers)
    summary = aggregate(runs, results, index, densities, checkpoints)
    shown = primary_checkpoint(checkpoints)
    document = {"protocol": args.protocol, "first_seed": args.seed, "episodes": args.episodes,
                "checkpoints": checkpoints, "paper": list(PAPER_ROWS), **summary}
    (args.out / "methods.json").write_text(json.dumps(document, indent=1, allow_nan=False))
    configs = args.out / "configs"
    configs.mkdir(exist_ok=True)
    for run in runs:  # each run's whole configuration beside the table (small files)
        shutil.copyfile(run.path / "config.json", configs / f"{run.path.name}.json")
    table = markdown(summary, densities, args.protocol, args.seed, args.episodes)
    if unfinished:
        table += "\n\nLeft out, not trained to their budget: " + ", ".join(
            f"{r.path.name} ({r.trained:,} of {r.budget:,} steps)" for r in unfinished) + "."
    (args.out / "methods.md").write_text(table + "\n")
    for density in densities:
        plot_episodes(summary, results, index, density, args.out / f"episode_{density:g}.png",
                      checkpoint=shown)
        plot_learning(summary, runs, density, args.out / f"learning_{density:g}.png",
                      checkpoint=shown)
    learned = [c for c in summary["cells"] if c["shield"] and c["checkpoint"] == shown]
    if learned:
        best = max(learned, key=lambda c: c["figures"]["avg_speed_mps"]["mean"])
        top = max(best["runs"], key=lambda r: r["avg_speed_mps"])
        plot_snapshot(Path(top["path"]) / "checkpoints" / shown, best["density"], best["obs"],
                      args.protocol, args.seed, args.out / "snapshot.png", extra)
    print(table)
    print(f"[methods] wrote {args.out / 'methods.md'}, methods.json and the PNGs",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
