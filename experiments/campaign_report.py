"""The table and curves of a campaign (:mod:`experiments.campaign`): every run's ``best`` and
``last`` on held-out episodes, grouped by setting.

A run named ``<setting>-s<seed>`` is one seed of its setting. Each of its two checkpoints runs
``--episodes`` held-out episodes of the report stream under the run's own scenario (its ``--set``
values; episodes never cut short at a collision), cached under ``results/<campaign>/eval/`` with
the digest of the weights it judged. Per setting and checkpoint the table gives the mean over the
seeds of each run's episode mean, with a 95 % interval over all the setting's episodes (seeds
pooled: with 2 seeds an interval across seeds says little, so the pooled one is given and the
seeds' own means are listed); the difference to the baseline setting, paired episode by episode
on the same seeds (pooled over the training seeds, so it leaves the seeds' spread out), beside
each seed's own difference and an interval that holds the seeds' spread
(:func:`add_seed_intervals`), with a verdict on each interval; and each run's paired ``best -
last`` with the verdict of :func:`training.selection.best_not_worse`.

Writes ``table.md``, ``table.json`` and ``curves.png`` (the greedy evaluations on the selection
seeds and the training reward, mean over each setting's seeds) into the campaign's folder.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cav_core.seeds import REPORT_FIRST, check_evaluation_seeds
from experiments.campaign import CAMPAIGNS, Campaign
from experiments.curves import curve, moving_mean, read_metrics
from experiments.evaluate import evaluate_policy
from experiments.methods import policy_digest
from sim_bridge.config import recorded_values
from sim_bridge.stats import mean_ci95, paired_difference, t_quantile_975
from training.selection import best_not_worse, outcome

KEYS: tuple[tuple[str, str, int], ...] = (
    ("avg_speed_mps", "speed m/s", 2),
    ("avg_moving_speed_mps", "moving speed m/s", 2),
    ("collisions", "collisions/ep", 2),
    ("episode_reward", "reward", 1),
    ("avg_fuel_ml_s", "fuel ml/s", 2),
)
CHECKPOINTS = ("best", "last")
COMPARED = ("avg_speed_mps", "collisions", "episode_reward")
"""The figures a setting is compared with its baseline on."""


def setting_of(run_name: str) -> tuple[str, int]:
    """``(setting, seed)`` of a run named ``<setting>-s<seed>``."""
    setting, sep, seed = run_name.rpartition("-s")
    if not sep or not seed.isdigit():
        raise ValueError(f"run {run_name!r} is not named <setting>-s<seed>")
    return setting, int(seed)


def held_out(run: Path, checkpoint: str, cache_dir: Path, first_seed: int,
             episodes: int) -> list[dict[str, Any]]:
    """The per-episode records of ``run``'s ``checkpoint`` on the held-out episodes, under the
    run's own scenario; from the cache when it judged the same weights."""
    folder = run / "checkpoints" / checkpoint
    digest = policy_digest(str(folder))
    cache = cache_dir / f"{run.name}-{checkpoint}-s{first_seed}x{episodes}.json"
    for other in (checkpoint, *CHECKPOINTS):  # best may be last: the same weights run once
        known = cache_dir / f"{run.name}-{other}-s{first_seed}x{episodes}.json"
        if known.is_file():
            cached = json.loads(known.read_text())
            if cached.get("policy_sha1") == digest:
                if known != cache:
                    cache.write_text(known.read_text())
                return list(cached["episodes"])
    config = json.loads((run / "config.json").read_text())
    train = config["train"]
    # a run recorded by an earlier version is judged in the scenario it trained in
    result = evaluate_policy(str(folder), float(train["density"]),
                             recorded_values(train.get("env", {})), first_seed, episodes)
    result["policy_sha1"] = digest
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(result, allow_nan=False))
    print(f"[report] {run.name} {checkpoint}: "
          f"{np.mean([r['avg_speed_mps'] for r in result['episodes']]):.2f} m/s", flush=True)
    return list(result["episodes"])


def best_minus_last(best: list[dict[str, Any]], last: list[dict[str, Any]],
                    run: str) -> dict[str, Any]:
    """``best - last`` on the same held-out episodes (paired by seed): ``{"mean", "ci95"}`` per
    figure of :data:`COMPARED`, and ``best_not_worse`` (:func:`training.selection.
    best_not_worse`); ``ValueError`` naming ``run`` when the two ran different episodes."""
    best, last = (sorted(r, key=lambda e: int(e["seed"])) for r in (best, last))
    if [int(r["seed"]) for r in best] != [int(r["seed"]) for r in last]:
        raise ValueError(f"{run}: best and last ran different episodes")
    diffs = {key: [float(x[key]) - float(y[key]) for x, y in zip(best, last, strict=True)]
             for key in COMPARED}
    return {**{key: dict(zip(("mean", "ci95"), mean_ci95(v), strict=True))
               for key, v in diffs.items()},
            "best_not_worse": best_not_worse(diffs["collisions"], diffs["episode_reward"])}


def _per_seed(entry: dict[str, Any]) -> str:
    return ", ".join(f"{d:+.2f}" for d in entry["per_seed"])


def verdict(collisions: dict[str, float], reward: dict[str, float]) -> str:
    """A setting against its baseline from the paired differences (``{"mean", "ci95"}``) of
    collisions and episode reward: ``better``, ``worse``, ``trade`` or ``no difference``, as the
    selection rule weighs two networks (:func:`training.selection.outcome`)."""
    return outcome((collisions["mean"], collisions["ci95"]), (reward["mean"], reward["ci95"]))


def add_seed_intervals(rows: list[dict[str, Any]]) -> dict[str, dict[str, float | int]]:
    """Give every compared row an interval that holds the training seeds' spread, and its
    verdict on it (``seed_ci95``, ``verdict_seeds``); returns the pooled noise per checkpoint
    and figure (``{"sd", "dof"}``).

    Why: the paired interval over episodes (``ci95``) says how sure the held-out mean of *these*
    networks is; it says nothing of how another training seed would have come out, and a change
    as small as one setting sends training down another path. A setting's effect in seed ``s``
    is ``d_s`` (its per-seed paired difference); across seeds ``d_s`` scatters by the training
    noise, taken as one standard deviation for every compared setting of the campaign and
    estimated by pooling each row's scatter about its own mean (``sum (d_s - mean d)^2``,
    ``n - 1`` degrees of freedom per row). A row's interval is then ``t(dof) sd / sqrt(n)``
    with the pooled degrees of freedom, defined for a row of one seed too. Without a row of two
    seeds there is no estimate, and no seed interval."""
    noise: dict[str, dict[str, float | int]] = {}
    for checkpoint in CHECKPOINTS:
        compared = [r for r in rows if r["checkpoint"] == checkpoint and "baseline" in r]
        for key in COMPARED:
            entries = [r[f"vs_{r['baseline']}_{key}"] for r in compared]
            squares = sum(float(np.sum((np.array(e["per_seed"]) - np.mean(e["per_seed"])) ** 2))
                          for e in entries)
            dof = sum(len(e["per_seed"]) - 1 for e in entries)
            if dof < 1:
                continue
            sd = math.sqrt(squares / dof)
            noise[f"{checkpoint}/{key}"] = {"sd": sd, "dof": dof}
            for entry in entries:
                entry["seed_ci95"] = t_quantile_975(dof) * sd / math.sqrt(len(entry["per_seed"]))
        for row in compared:
            against = row["baseline"]
            collisions, reward = (row[f"vs_{against}_{k}"] for k in ("collisions",
                                                                     "episode_reward"))
            if "seed_ci95" in collisions and "seed_ci95" in reward:
                row["verdict_seeds"] = verdict(
                    {"mean": collisions["mean"], "ci95": collisions["seed_ci95"]},
                    {"mean": reward["mean"], "ci95": reward["seed_ci95"]})
    return noise


def _pm(value: tuple[float, float] | None, digits: int) -> str:
    return "-" if value is None else f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}"


def build(campaign: Campaign, results: Path, first_seed: int, episodes: int,
          baseline: str | None) -> dict[str, Any]:
    """Evaluate (or read) every kept run's checkpoints and aggregate them by setting."""
    runs_dir = results / "runs"
    records: dict[tuple[str, int, str], list[dict[str, Any]]] = {}
    schedules: dict[tuple[str, int], dict[str, Any]] = {}
    for run in campaign.runs:
        folder = runs_dir / run.name
        if not (folder / "checkpoints" / "last").is_dir():
            continue
        setting, seed = setting_of(run.name)
        for checkpoint in CHECKPOINTS:
            records[(setting, seed, checkpoint)] = sorted(
                held_out(folder, checkpoint, results / "eval", first_seed, episodes),
                key=lambda r: int(r["seed"]))
        config = json.loads((folder / "config.json").read_text())
        schedules[(setting, seed)] = config.get("schedule", {}).get("done", {})
    settings = list(dict.fromkeys(s for s, _, _ in records))
    base = baseline if baseline in settings else (settings[0] if settings else None)
    rows: list[dict[str, Any]] = []
    for setting in settings:
        seeds = sorted({s for st, s, _ in records if st == setting})
        for checkpoint in CHECKPOINTS:
            per_seed = [records[(setting, s, checkpoint)] for s in seeds]
            row: dict[str, Any] = {"setting": setting, "checkpoint": checkpoint, "seeds": seeds,
                                   "episodes": sum(len(r) for r in per_seed)}
            for key, _, _ in KEYS:
                run_means = [float(np.mean([e[key] for e in r])) for r in per_seed]
                pooled = [float(e[key]) for r in per_seed for e in r]
                row[key] = {"mean": float(np.mean(run_means)), "ci95": mean_ci95(pooled)[1],
                            "per_seed": run_means}
            against = campaign.baselines.get(setting, base)
            shared = [s for s in seeds if (against, s, checkpoint) in records]
            if against is not None and setting != against and shared:
                row["baseline"] = against
                for key in COMPARED:
                    a, b = ([[float(e[key]) for e in records[(name, s, checkpoint)]]
                             for s in shared] for name in (setting, against))
                    mean, half = paired_difference([v for x in a for v in x],
                                                   [v for y in b for v in y])
                    effects = [paired_difference(x, y)[0] for x, y in zip(a, b, strict=True)]
                    row[f"vs_{against}_{key}"] = {"mean": mean, "ci95": half, "seeds": shared,
                                                  "per_seed": effects}
                row["verdict"] = verdict(row[f"vs_{against}_collisions"],
                                         row[f"vs_{against}_episode_reward"])
            rows.append(row)
    noise = add_seed_intervals(rows)
    verdicts = []
    for (setting, seed, checkpoint), best in sorted(records.items()):
        if checkpoint != "best":
            continue
        verdicts.append({
            "run": f"{setting}-s{seed}", "setting": setting, "seed": seed,
            **best_minus_last(best, records[(setting, seed, "last")], f"{setting}-s{seed}"),
            "schedule": schedules.get((setting, seed), {}),
        })
    return {"campaign": campaign.name, "description": campaign.description,
            "held_out_seeds": [first_seed, first_seed + episodes - 1], "baseline": base,
            "seed_noise": noise, "panels": [[title, list(drawn)] for title, drawn in
                                            campaign.panels],
            "rows": rows, "best_vs_last": verdicts}


def _compared(entry: dict[str, Any], digits: int) -> str:
    text = _pm((entry["mean"], entry["ci95"]), digits)
    return text + (f" (± {entry['seed_ci95']:.{digits}f})" if "seed_ci95" in entry else "")


def _noise_text(seed_noise: dict[str, dict[str, float | int]]) -> str:
    """The pooled training-seed noise of ``last`` in words (:func:`add_seed_intervals`)."""
    last = {key.partition("/")[2]: value for key, value in seed_noise.items()
            if key.startswith("last/")}
    if "collisions" not in last:
        return "none here: no compared setting has 2 seeds"
    figures = ", ".join(f"{last[key]['sd']:.2f} {unit}" for key, unit in (
        ("avg_speed_mps", "m/s"), ("collisions", "collisions"), ("episode_reward", "reward"))
        if key in last)
    return (f"on `last` a standard deviation across seeds of {figures}, with "
            f"{last['collisions']['dof']} degrees of freedom")


def panel_table(table: dict[str, Any]) -> list[str]:
    """The comparisons of ``last`` again, grouped by the campaign's panels (the ablation: each
    trick added to ``original`` and removed from ``modified``, side by side), each setting once
    (in its first panel); no lines for a campaign without panels."""
    panels = table.get("panels") or []
    rows = {r["setting"]: r for r in table["rows"] if r["checkpoint"] == "last"}
    if not panels:
        return []
    lines = ["", "`last` against its baseline, by panel (speed per seed in brackets; ± the "
             "episodes' interval, then the seeds'):", "",
             "| panel | setting | against | speed m/s | collisions/ep | reward | verdict "
             "(episodes) | verdict (seeds) |", "| --- " * 8 + "|"]
    shown: set[str] = set()
    for title, settings in panels:
        for setting in settings:
            row = rows.get(setting)
            if row is None or "baseline" not in row or setting in shown:
                continue
            shown.add(setting)
            against = row["baseline"]
            speed = row[f"vs_{against}_avg_speed_mps"]
            lines.append(
                f"| {title} | {setting} | `{against}` | {_compared(speed, 2)} "
                f"[{_per_seed(speed)}] | "
                f"{_compared(row[f'vs_{against}_collisions'], 2)} | "
                f"{_compared(row[f'vs_{against}_episode_reward'], 1)} | {row['verdict']} | "
                f"{row.get('verdict_seeds', '-')} |")
    return lines


def markdown(table: dict[str, Any]) -> str:
    """``table.md`` of :func:`build`'s document."""
    first, last_seed = table["held_out_seeds"]
    noise = _noise_text(table["seed_noise"])
    lines = [
        f"# Campaign `{table['campaign']}`: {table['description']}", "",
        f"Held-out cold episodes, seeds {first:,}-{last_seed:,} (report stream), each run's "
        f"`best` and `last`. A figure is the mean over the seeds of each run's episode mean, "
        f"± the 95 % interval over the setting's episodes (seeds pooled). The comparison columns "
        f"are the paired differences to the setting's baseline on the same episodes and "
        f"training seeds: mean ± the interval over episodes, then in brackets ± the interval "
        f"that holds the training seeds' spread (the scatter of the per-seed differences, "
        f"pooled over the compared settings: {noise}); `per seed` lists each seed's speed "
        f"difference. A verdict weighs collisions and reward as the selection rule does "
        f"(better: not worse in either beyond the interval, better in one), on the episodes' "
        f"interval and on the seeds'.", "",
        "| setting | ckpt | seeds | " + " | ".join(label for _, label, _ in KEYS)
        + " | against | speed | collisions | reward | per seed: speed | verdict (episodes) "
          "| verdict (seeds) |",
        "| --- | --- | --- | " + " | ".join("---" for _ in KEYS) + " | --- " * 7 + "|",
    ]
    for row in table["rows"]:
        cells = [_pm((row[k]["mean"], row[k]["ci95"]), d) for k, _, d in KEYS]
        against = row.get("baseline")
        versus = [f"`{against}`" if against else "-"] + [
            _compared(row[f"vs_{against}_{k}"], d) if against else "-"
            for k, d in (("avg_speed_mps", 2), ("collisions", 2), ("episode_reward", 1))]
        versus.append(_per_seed(row[f"vs_{against}_avg_speed_mps"]) if against else "-")
        versus += [row.get("verdict", "-"), row.get("verdict_seeds", "-")]
        lines.append(f"| {row['setting']} | {row['checkpoint']} | "
                     f"{','.join(map(str, row['seeds']))} | " + " | ".join(cells + versus) + " |")
    lines += panel_table(table)
    lines += ["", "Per run: `best - last` on the same episodes (mean ± 95 % CI), the verdict "
              "(`best` not worse: no more collisions beyond the interval and no less reward "
              "beyond its interval), and what the schedules did.",
              "", "| run | collisions | speed m/s | reward | best not worse | updates | lr at the "
              "end | target copies |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for v in table["best_vs_last"]:
        sched = v["schedule"]
        copies = (sched.get("target_copies") if not sched.get("target_tau")
                  else f"soft, tau {sched['target_tau']}")
        lines.append(
            f"| {v['run']} | {_pm((v['collisions']['mean'], v['collisions']['ci95']), 2)} | "
            f"{_pm((v['avg_speed_mps']['mean'], v['avg_speed_mps']['ci95']), 2)} | "
            f"{_pm((v['episode_reward']['mean'], v['episode_reward']['ci95']), 1)} | "
            f"{'yes' if v['best_not_worse'] else '**no**'} | {sched.get('updates', '-')} | "
            f"{sched.get('lr_end', float('nan')):.2e} | {copies if copies is not None else '-'} |")
    return "\n".join(lines) + "\n"


PANEL_STYLES: tuple[tuple[str, str], ...] = (("0.55", "--"), ("tab:blue", "-"), ("k", "--"),
                                             ("tab:orange", "-"))
"""Colour and line of a panel's first, second, ... setting (the ablation: ``original``, a trick
added to it, ``modified``, the trick removed from it), the same in every panel."""
CURVE_KEYS: tuple[tuple[str, str], ...] = (
    ("episode_reward", "training reward\n(moving mean of 50)"),
    ("eval_reward", "greedy reward\n(selection seeds)"),
    ("eval_speed", "greedy speed m/s"), ("eval_collisions", "greedy collisions/ep"))


def setting_curves(campaign: Campaign, results: Path
                   ) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray, int]]]:
    """Per setting and :data:`CURVE_KEYS` key: ``(env_steps, mean over the seeds, seeds)`` of
    the kept runs' curves, cut to the shortest run (the training reward as its moving mean)."""
    by_setting: dict[str, list[list[dict[str, str]]]] = {}
    for run in campaign.runs:
        folder = results / "runs" / run.name
        if (folder / "metrics.csv").is_file():
            by_setting.setdefault(setting_of(run.name)[0], []).append(read_metrics(folder))
    out: dict[str, dict[str, tuple[np.ndarray, np.ndarray, int]]] = {}
    for setting, runs in by_setting.items():
        for key, _ in CURVE_KEYS:
            series = [curve(rows, key) for rows in runs]
            length = min(len(x) for x, _ in series)
            if length == 0:
                continue
            y = np.mean([s[1][:length] for s in series], axis=0)
            out.setdefault(setting, {})[key] = (
                series[0][0][:length], moving_mean(y) if key == "episode_reward" else y,
                len(runs))
    return out


def plot_curves(campaign: Campaign, results: Path, path: Path) -> None:
    """The settings' learning curves: the greedy evaluations' reward, speed and collisions on
    the selection seeds and the training reward, each the mean over the seeds. With
    ``campaign.panels``, one column per panel, each drawing its own settings in the same styles
    (:data:`PANEL_STYLES`), so a trick's two directions sit beside their baselines; otherwise
    every setting in one column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = setting_curves(campaign, results)
    panels = campaign.panels or (("", tuple(curves)),)
    columns = len(panels)
    fig, axes = plt.subplots(len(CURVE_KEYS), columns, figsize=(max(9.0, 3.6 * columns), 11),
                             sharex=True, sharey="row", squeeze=False)
    for column, (title, settings) in enumerate(panels):
        for index, setting in enumerate(settings):
            colour, line = (PANEL_STYLES[index % len(PANEL_STYLES)] if campaign.panels
                            else (None, "-"))
            for row, (key, _) in enumerate(CURVE_KEYS):
                if key not in curves.get(setting, {}):
                    continue
                x, y, seeds = curves[setting][key]
                axes[row][column].plot(
                    x, y, line if key == "episode_reward" else line + "o", color=colour,
                    markersize=2, linewidth=1.2, label=f"{setting} ({seeds} seeds)")
        axes[0][column].set_title(title)
        if axes[0][column].get_legend_handles_labels()[0]:
            axes[0][column].legend(fontsize=7)
        axes[-1][column].set_xlabel("environment steps")
    for row, (_, label) in enumerate(CURVE_KEYS):
        axes[row][0].set_ylabel(label)
        for ax in axes[row]:
            ax.grid(alpha=0.3)
    fig.suptitle(f"campaign {campaign.name}: mean over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.campaign_report",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("campaign", choices=sorted(CAMPAIGNS))
    parser.add_argument("--results", type=Path, default=None,
                        help="the campaign's committed folder (default: results/<campaign>)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=REPORT_FIRST,
                        help="first held-out seed (report stream; default: %(default)s)")
    parser.add_argument("--baseline", default="base", help="the setting differences are to")
    args = parser.parse_args(argv)
    try:
        check_evaluation_seeds(args.seed, args.episodes, report=True)
    except ValueError as exc:
        print(f"campaign_report: {exc}", file=sys.stderr)
        return 2
    campaign = CAMPAIGNS[args.campaign]
    results = args.results or Path("results") / campaign.name
    table = build(campaign, results, args.seed, args.episodes, args.baseline)
    (results / "table.json").write_text(json.dumps(table, indent=1, allow_nan=False))
    text = markdown(table)
    (results / "table.md").write_text(text)
    plot_curves(campaign, results, results / "curves.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
