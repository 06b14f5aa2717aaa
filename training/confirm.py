"""The end of a run's checkpoint selection: ``best`` confirmed on episodes its choice never saw.

:func:`training.selection.select_best` proposes the latest evaluation that no other dominates on
the in-training selection episodes (the same 30 seeds every time). Picking among 38 networks on
one block of episodes favours whichever got lucky there, so a proposal other than the last
networks is run again, beside the last networks, on :data:`~training.selection.CONFIRM_EPISODES`
fresh episodes of the selection stream (from :data:`~cav_core.seeds.CONFIRM_FIRST`, which no
evaluation runs), greedy, as the in-training evaluations run (the same scenario and batched
network); it stays ``best`` only if it dominates the last networks there (rule 3 of
:mod:`training.selection`). The figures and the verdict go into
``selection.json``'s ``confirmation``, which a later :func:`finish_selection` of the same proposal
reuses instead of running the episodes again.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

import torch

from cav_core.seeds import CONFIRM_FIRST
from cav_nodes.checkpoint import load_checkpoint
from cav_nodes.policies import NetworkTeam
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig, recorded_values
from sim_bridge.scenario import generate
from training.rollout import run_episodes
from training.run import EVALS_DIR, copy_best, write_selection
from training.selection import CONFIRM_EPISODES, Evaluation, dominates, select_best
from training.state import STATE_DIR


def evaluations_of(run_dir: Path, document: dict[str, Any]) -> list[Evaluation]:
    """The run's in-training evaluations, from its ``selection.json`` ``document``'s per-episode
    figures or, for a run of an earlier version that did not write them there, from its
    resumable state."""
    rows = document["evaluations"]
    if all("per_episode" in row for row in rows):
        return [Evaluation.from_dict(row["per_episode"]) for row in rows]
    state = json.loads((run_dir / STATE_DIR / "state.json").read_text())["state"]
    return [Evaluation.from_dict(e) for e in state["selection"]]


def greedy_figures(folder: Path, density: float, env: dict[str, Any], index: int,
                   first_seed: int, episodes: int) -> Evaluation:
    """``episodes`` greedy episodes of the checkpoint ``folder`` from ``first_seed`` in the
    run's evaluation scenario (``density``, its ``env`` fields, episodes never cut short at a
    collision) with the batched network the in-training evaluations run, as an
    :class:`Evaluation` numbered ``index``."""
    torch.set_num_threads(1)
    config = EnvConfig.for_evaluation(density, env)
    spec = spec_for(config, generate(config.scenario, step_length_s=config.step_length_s))
    agent = load_checkpoint(folder, spec=spec).agent
    team = NetworkTeam(agent, config.n_agents, epsilon=0.0)
    records = sorted(run_episodes(team, episodes, first_seed, config),
                     key=lambda r: int(r["seed"]))
    return Evaluation(index, 0, tuple(int(r["seed"]) for r in records),
                      tuple(float(r["collisions"]) for r in records),
                      tuple(float(r["episode_reward"]) for r in records))


def _summary(evaluation: Evaluation) -> dict[str, Any]:
    return {"index": evaluation.index, "mean_collisions": evaluation.mean_collisions,
            "mean_reward": evaluation.mean_reward, "per_episode": evaluation.as_dict()}


def finish_selection(run_dir: Path, episodes: int = CONFIRM_EPISODES) -> int:
    """Apply the selection rule to a finished run's evaluations and confirm its proposal:
    ``checkpoints/best`` and ``selection.json`` become what the rule keeps (the proposal if it
    dominates the last networks on ``episodes`` confirmation episodes, else the last
    networks). ``episodes=0`` keeps the proposal unconfirmed (tiny runs; said in the file).
    Returns the index of the evaluation ``best`` holds."""
    run_dir = Path(run_dir)
    document = json.loads((run_dir / "selection.json").read_text())
    evaluations = evaluations_of(run_dir, document)
    proposed = select_best(evaluations)
    last = max(evaluations, key=lambda e: e.index)
    previous = document.get("confirmation")
    confirmation: dict[str, Any]
    if proposed.index == last.index:
        best, confirmation = last, {"needed": False}
    elif episodes <= 0:
        best, confirmation = proposed, {"needed": True, "episodes": 0,
                                        "kept": "proposed (not confirmed: no episodes)"}
    elif (previous and previous.get("episodes") == episodes
          and previous.get("proposed", {}).get("index") == proposed.index
          and previous.get("last", {}).get("index") == last.index):
        confirmation = previous
        best = proposed if previous["proposal_dominates"] else last
    else:
        train = json.loads((run_dir / "config.json").read_text())["train"]
        density, env = float(train["density"]), dict(train.get("env", {}))
        evals = run_dir / "checkpoints" / EVALS_DIR
        print(f"[select] confirming evaluation {proposed.index} against the last "
              f"({last.index}) on {episodes} episodes from seed {CONFIRM_FIRST:,}",
              file=sys.stderr, flush=True)
        figures = [greedy_figures(evals / f"{e.index:03d}", density, env, e.index,
                                  CONFIRM_FIRST, episodes) for e in (proposed, last)]
        kept = dominates(figures[0], figures[1])
        best = proposed if kept else last
        confirmation = {"needed": True, "episodes": episodes,
                        "seeds": [CONFIRM_FIRST, CONFIRM_FIRST + episodes - 1],
                        "proposed": _summary(figures[0]), "last": _summary(figures[1]),
                        "proposal_dominates": kept}
    copy_best(run_dir, best.index)
    write_selection(run_dir, evaluations, best, confirmation)
    return best.index


LEGACY_RECORD = "legacy_selection.json"
"""What :func:`confirm_kept_best` decided for a run trained under a rule before issue 31."""
LEGACY_BEST = "best-before-issue-31"
"""Where a demoted ``best`` of such a run stays (its figures in older tables refer to it)."""


def confirm_kept_best(run_dir: Path, episodes: int = CONFIRM_EPISODES) -> bool:
    """Bring a run trained under a rule before issue 31 up to today's rule, on what it kept.

    Such a run has no ``selection.json`` and kept only two networks: ``best`` (its old rule's
    pick: fewest mean collisions, then reward, on 10 episodes) and ``last``. Today's rule keeps an
    earlier network only if it dominates the last ones on fresh episodes, so the two run the
    :data:`~cav_core.seeds.CONFIRM_FIRST` block of the selection stream (``episodes`` greedy
    episodes, as :func:`finish_selection` confirms); ``best`` stays only if it dominates.
    Otherwise it moves to ``checkpoints/`` :data:`LEGACY_BEST` and ``best`` becomes a copy of
    ``last``. The figures and the decision go into :data:`LEGACY_RECORD`, which a second call
    reads instead of running the episodes again. Returns whether the old ``best`` stayed.
    ``ValueError`` for a run that has a ``selection.json`` (:func:`finish_selection` is its
    rule) or lacks either checkpoint."""
    run_dir = Path(run_dir)
    checkpoints = run_dir / "checkpoints"
    record_path = run_dir / LEGACY_RECORD
    if (run_dir / "selection.json").is_file():
        raise ValueError(f"{run_dir} has a selection.json: finish_selection applies the rule")
    if record_path.is_file():
        return bool(json.loads(record_path.read_text())["old_best_kept"])
    for name in ("best", "last"):
        if not (checkpoints / name / "meta.json").is_file():
            raise ValueError(f"{run_dir} has no checkpoints/{name}")
    train = json.loads((run_dir / "config.json").read_text())["train"]
    # recorded by an earlier version: its names and defaults read as they were then
    density, env = float(train["density"]), recorded_values(train.get("env", {}))
    steps = [int(json.loads((checkpoints / n / "meta.json").read_text())["steps"])
             for n in ("best", "last")]
    print(f"[select] {run_dir}: the old best ({steps[0]:,} steps) against the last "
          f"({steps[1]:,}) on {episodes} episodes from seed {CONFIRM_FIRST:,}",
          file=sys.stderr, flush=True)
    figures = [greedy_figures(checkpoints / name, density, env, index, CONFIRM_FIRST, episodes)
               for index, name in enumerate(("best", "last"))]
    kept = steps[0] == steps[1] or dominates(figures[0], figures[1])
    if not kept:
        shutil.rmtree(checkpoints / LEGACY_BEST, ignore_errors=True)
        (checkpoints / "best").rename(checkpoints / LEGACY_BEST)
        shutil.copytree(checkpoints / "last", checkpoints / "best")
    record_path.write_text(json.dumps({
        "rule": "training.selection (issue 31), on the two networks an earlier rule kept",
        "episodes": episodes, "seeds": [CONFIRM_FIRST, CONFIRM_FIRST + episodes - 1],
        "old_best": {"steps": steps[0], **_summary(figures[0])},
        "last": {"steps": steps[1], **_summary(figures[1])},
        "old_best_kept": kept,
        "best": "the old best" if kept else f"last (the old best is checkpoints/{LEGACY_BEST})",
    }, indent=1, allow_nan=False))
    return kept


def main(argv: list[str] | None = None) -> int:
    """``python -m training.confirm RUN...``: :func:`confirm_kept_best` for runs trained before
    issue 31 (``--episodes``, default :data:`CONFIRM_EPISODES`); 2 with a message on bad input."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m training.confirm",
                                     description="Bring runs trained before issue 31 up to "
                                                 "today's selection rule.")
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=CONFIRM_EPISODES)
    args = parser.parse_args(argv)
    for run in args.runs:
        try:
            kept = confirm_kept_best(run, args.episodes)
        except ValueError as exc:
            print(f"training.confirm: {exc}", file=sys.stderr)
            return 2
        print(f"{run}: {'the old best stays' if kept else 'best is now last'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
