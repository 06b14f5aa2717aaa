"""Campaigns of training runs that outlive a session: run, resume, keep.

A campaign is an ordered list of ``cav-train`` runs (:data:`CAMPAIGNS`). ``python -m
experiments.campaign NAME`` works through it one run at a time: a run whose committed copy under
``results/<campaign>/runs/<run>`` holds the whole budget is left alone (taken from the copy, never
trained again); a run with a resumable state under ``--runs`` is resumed exactly (``cav-train
--resume``); any other starts. A finished run is copied at once into the committed folder, small:
``config.json``, ``metrics.csv``, ``learning_curve.png``, ``selection.json`` (the greedy
evaluations ``best`` was picked from) and the ``best`` and ``last`` checkpoints. So a session may
stop at any moment, and the next one runs the same command.

The paper's setting (:data:`PAPER_SETTING`): no road side, the paper's reward and observation,
150 veh/h/lane, cold episodes (no warm-up) and random initial speeds, 1.5 M steps, the batch-16
recipe (docs/training.md, "The recipe").
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from training.confirm import finish_selection
from training.selection import CONFIRM_EPISODES

PAPER_SETTING: tuple[str, ...] = (
    "--density", "150", "--set", "road_side=none", "--set", "initial_speed=random",
)
"""``cav-train`` flags of the paper's setting (cold: no warm-up, the default)."""
BUDGET = 1_500_000


@dataclass(frozen=True)
class CampaignRun:
    """One run of a campaign: its name (its folder) and what it adds to the paper's setting."""

    name: str
    variant: str
    seed: int
    flags: tuple[str, ...] = ()
    steps: int = BUDGET
    same_as: str = ""
    """``CAMPAIGN/RUN``: another campaign's run with the same command but for ``--out``
    (tests/test_campaign.py checks that they parse to one configuration); once that one is
    committed, this one is a copy of it, never trained twice."""

    def command(self, folder: Path) -> list[str]:
        return ["--variant", self.variant, "--seed", str(self.seed), "--steps", str(self.steps),
                *PAPER_SETTING, *self.flags, "--out", str(folder)]


@dataclass(frozen=True)
class Campaign:
    name: str
    description: str
    runs: tuple[CampaignRun, ...] = field(default_factory=tuple)
    baselines: dict[str, str] = field(default_factory=dict)
    """The setting each setting is compared with in the report, where it is not the report's
    ``--baseline`` (the ablation: a trick added to ``original`` against ``original``, one
    removed from ``modified`` against ``modified``)."""
    panels: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """The report's curves side by side: each panel's title and the settings it draws (the
    ablation: one panel per trick, with both baselines). Empty: every setting in one panel."""


SCHEDULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("--lr-decay-unit", "budget")),
    ("lr-episode", ("--lr-decay-unit", "episode")),
    ("lr-100ep", ("--lr-decay-unit", "100-episodes")),
    ("lr-none", ("--lr-decay-unit", "none")),
    # the target settings keep base's decay unit: one change at a time from base
    ("target-20", ("--lr-decay-unit", "budget", "--learner-set", "target_update_period=20")),
    ("tau-0.05", ("--lr-decay-unit", "budget", "--learner-set", "target_tau=0.05")),
)
"""Issue 31's schedule settings, one change at a time from ``qmix``'s recipe: the learning
rate's decay unit (``base``: the budget's, 509 decays, the default until this campaign chose per
100 episodes; per episode; per 100 episodes; none) and
the target networks' update (``base``: a copy every 100 updates, which at one update per 2
episodes is pymarl's 200 episodes; a copy every 20 updates; a soft update with tau 0.05)."""

PAPER_TWINS: dict[str, str] = {f"qmix-s{seed}": f"schedules/qmix-lr-100ep-s{seed}"
                                for seed in (0, 1)}
"""The paper campaign's runs that the schedules campaign trained already: ``qmix`` with the
default decay unit (100-episodes) is ``lr-100ep`` (tests/test_campaign.py checks the commands)."""

ABLATION_STEPS = 400_000
"""The ablation's budget: where the greedy curves of the paper setting have flattened. In the
1.5 M-step runs of ``qmix`` (the default decay unit: ``schedules``' ``lr-100ep``, 2 seeds) and
``qmix-original`` the selection evaluations reach their final level (about 665 reward, within
1 %) at 280-360 k steps and then only wobble; the earlier paper-budget runs said the same
(300-400 k). 400 k is also an evaluation's step (every 200 episodes, 40 k steps), and no
schedule of these runs depends on the budget (epsilon over 100 k steps, the decay per 100
episodes), so the ablation's curves compare with the first 400 k of the paper runs'."""
TRICKS: tuple[tuple[str, dict[str, object], dict[str, object]], ...] = (
    ("qlambda", {"target": "q_lambda", "td_lambda": 0.4}, {"target": "one_step", "td_lambda": 0.0}),
    ("clip", {"reward_clip": [-5.0, 10.0]}, {"reward_clip": None}),
    ("lr1e-4", {"lr": 1e-4}, {"lr": 5e-4}),
    ("decay", {"lr_decay": 0.991}, {"lr_decay": 1.0}),
    ("adam", {"optimiser": "adam"}, {"optimiser": "rmsprop"}),
    ("init", {"init": "paper"}, {"init": "torch"}),
)
"""The six differences between ``qmix-original`` and ``qmix`` (training.registry): each trick's
name, its values in ``qmix``, and in ``qmix-original``."""


PAPER_BATCH: tuple[str, ...] = ("--batch-size", "64")
"""The paper's batch (``training.config.PAPER_TRAINER_RECIPE``): the ablation runs
``original`` and ``modified`` with it too, seed 0, to check that the batch-16 recipe every
other run uses keeps their ranking (``modified-b64`` against ``original-b64``, beside
``modified`` against ``original``)."""


def learner_flags(values: dict[str, object]) -> tuple[str, ...]:
    """``--learner-set NAME=VALUE`` flags of ``values`` (VALUE as JSON)."""
    return tuple(flag for name, value in values.items()
                 for flag in ("--learner-set", f"{name}={json.dumps(value)}"))


def _ablation() -> tuple[CampaignRun, ...]:
    runs = []
    for seed in (0, 1):
        runs.append(CampaignRun(f"original-s{seed}", "qmix-original", seed, (), ABLATION_STEPS))
        runs.append(CampaignRun(f"modified-s{seed}", "qmix", seed, (), ABLATION_STEPS))
        for trick, modified, original in TRICKS:
            runs.append(CampaignRun(f"original+{trick}-s{seed}", "qmix-original", seed,
                                    learner_flags(modified), ABLATION_STEPS))
            runs.append(CampaignRun(f"modified-{trick}-s{seed}", "qmix", seed,
                                    learner_flags(original), ABLATION_STEPS))
    for variant, name in (("qmix-original", "original"), ("qmix", "modified")):
        runs.append(CampaignRun(f"{name}-b64-s0", variant, 0, PAPER_BATCH, ABLATION_STEPS))
    return tuple(runs)


CAMPAIGNS: dict[str, Campaign] = {
    "schedules": Campaign(
        "schedules", "qmix in the paper's setting, one schedule change at a time, 2 seeds",
        tuple(CampaignRun(f"qmix-{name}-s{seed}", "qmix", seed, flags)
              for seed in (0, 1) for name, flags in SCHEDULES),
    ),
    "ablation": Campaign(
        "ablation", f"the six tricks one at a time: each added alone to qmix-original, each "
        f"removed alone from qmix, {ABLATION_STEPS:,} steps, 2 seeds (and both at the paper's "
        f"batch 64, seed 0)", _ablation(),
        {**{f"original+{trick}": "original" for trick, _, _ in TRICKS},
         **{f"modified-{trick}": "modified" for trick, _, _ in TRICKS},
         "modified-b64": "original-b64"},
        (*((trick, ("original", f"original+{trick}", "modified", f"modified-{trick}"))
           for trick, _, _ in TRICKS),
         ("batch 64 (seed 0)", ("original", "original-b64", "modified", "modified-b64")))),
    "paper": Campaign(
        "paper", "the paper's three methods in its setting, 1.5 M steps, 3 seeds",
        tuple(CampaignRun(f"{variant}-s{seed}", variant, seed,
                          same_as=PAPER_TWINS.get(f"{variant}-s{seed}", ""))
              for variant in ("qmix", "qmix-original", "mappo") for seed in (0, 1, 2)),
    ),
}


def finished(folder: Path, steps: int) -> bool:
    """Whether ``folder``'s last checkpoint holds ``steps`` environment steps."""
    meta = folder / "checkpoints" / "last" / "meta.json"
    return meta.is_file() and int(json.loads(meta.read_text())["steps"]) >= steps


def keep(run_folder: Path, kept: Path) -> None:
    """Copy what is committed of a finished run into ``kept`` (replacing it), its ``best``
    chosen again by today's rule and confirmed (:func:`training.confirm.finish_selection`, with
    the run's ``confirm_episodes``: a run trained under an earlier rule is brought up to it)."""
    if (run_folder / "selection.json").is_file():
        train = json.loads((run_folder / "config.json").read_text())["train"]
        finish_selection(run_folder, int(train.get("confirm_episodes", CONFIRM_EPISODES)))
    staging = kept.with_name(kept.name + ".tmp")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "metrics.csv", "learning_curve.png", "selection.json"):
        if (run_folder / name).is_file():
            shutil.copy2(run_folder / name, staging / name)
    for name in ("best", "last"):
        shutil.copytree(run_folder / "checkpoints" / name, staging / "checkpoints" / name)
    shutil.rmtree(kept, ignore_errors=True)
    staging.rename(kept)


def run_campaign(campaign: Campaign, runs: Path, results: Path, bin_dir: Path,
                 only: set[str] | None = None) -> int:
    """Work through ``campaign`` (see the module docstring); the exit code of the first run
    that fails or is stopped, else 0."""
    for run in campaign.runs:
        if only and run.name not in only:
            continue
        folder, kept = runs / run.name, results / "runs" / run.name
        if finished(kept, run.steps):
            print(f"[campaign] {run.name}: finished (committed)", flush=True)
            continue
        if run.same_as:
            twin = results.parent / run.same_as.replace("/", "/runs/", 1)
            if finished(twin, run.steps):
                shutil.rmtree(kept, ignore_errors=True)
                shutil.copytree(twin, kept)
                print(f"[campaign] {run.name}: the same run as {run.same_as}, copied from its "
                      f"committed folder", flush=True)
                continue
        if not finished(folder, run.steps):
            if (folder / "state" / "state.json").is_file():
                command = [str(bin_dir / "cav-train"), "--resume", str(folder)]
            else:
                command = [str(bin_dir / "cav-train"), *run.command(folder), "--overwrite"]
            print(f"[campaign] {run.name}: {' '.join(command)}", flush=True)
            code = subprocess.call(command)
            if code != 0:
                return code
        keep(folder, kept)
        print(f"[campaign] {run.name}: kept in {kept}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.campaign",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("campaign", choices=sorted(CAMPAIGNS))
    parser.add_argument("--runs", type=Path, default=Path("runs"),
                        help="where the run folders live while they train (default: runs)")
    parser.add_argument("--results", type=Path, default=None,
                        help="the committed folder (default: results/<campaign>)")
    parser.add_argument("--only", action="append", default=None, metavar="RUN",
                        help="only this run (repeatable)")
    parser.add_argument("--list", action="store_true", help="print the runs and exit")
    args = parser.parse_args(argv)
    campaign = CAMPAIGNS[args.campaign]
    results = args.results or Path("results") / campaign.name
    if args.list:
        for run in campaign.runs:
            state = ("finished" if finished(results / "runs" / run.name, run.steps) else
                     "to run")
            print(f"{run.name:28s} {state:9s} {' '.join(run.command(Path('...')))}")
        return 0
    bin_dir = Path(sys.executable).parent
    return run_campaign(campaign, args.runs / campaign.name, results, bin_dir,
                        set(args.only) if args.only else None)


if __name__ == "__main__":
    sys.exit(main())
