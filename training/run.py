"""One training run's folder: its learner and replay, ``config.json``, ``metrics.csv`` and
TensorBoard scalars, its checkpoints and its resumable state.

``metrics.csv`` has one row per training episode (its ``seed``, reward, collisions, the update's
loss and the method's own quantities: ``mean_q`` and ``epsilon`` for the value methods,
``value_mean``, ``entropy`` and ``approx_kl`` for PPO) and one row per greedy evaluation (its
``eval_seeds`` as ``first-last``, on the selection stream of :mod:`cav_core.seeds`, and its
figures). TensorBoard keys are namespaced as CleanRL's (``charts/``, ``losses/``, ``eval/``).

A run is resumable at any moment: the loops call :meth:`Run.save_state` at every evaluation, every
:data:`STATE_EVERY_S` seconds and when asked to stop (Ctrl-C), and ``cav-train --resume RUN``
continues it exactly (:mod:`training.state` for the files): the rows written after the state are
dropped from ``metrics.csv`` (TensorBoard's ``purge_step`` drops its events), so a resumed run's
files equal an uninterrupted run's.
"""

from __future__ import annotations

import copy
import csv
import json
import random
import shutil
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path
from types import FrameType
from typing import Any, cast

import numpy as np
import torch

from cav_core.spec import CavSpec
from cav_nodes.agent_net import AgentNetConfig, AgentNetwork
from cav_nodes.checkpoint import Checkpoint, save_checkpoint
from msgs_schema.episode import Episode
from sim_bridge.config import EnvConfig, map_deprecated, recorded_values
from training.config import TrainConfig
from training.device import device_name, resolve_device
from training.learner import Learner, LearnerConfig, schedule_after
from training.registry import ConfigLike, LearnerLike, method
from training.replay import EpisodeReplay
from training.selection import Evaluation, dominators, select_best
from training.state import (
    REPLAY_DIR,
    StateError,
    load_state,
    prune_replay_chunks,
    read_replay_chunks,
    save_state,
    write_replay_chunk,
)

Snapshot = tuple[AgentNetwork, Any]
"""A frozen copy of the agent network and the mixer or critic (``None`` for IQL)."""
METRIC_FIELDS = (
    "episode", "env_steps", "updates", "seed", "episode_reward", "collisions", "epsilon",
    "loss", "learning_rate", "mean_q", "value_mean", "entropy", "approx_kl", "eval_seeds",
    "eval_reward", "eval_collisions", "eval_speed", "wall_s",
)
"""Columns of ``metrics.csv`` (a method leaves the others' quantities empty)."""
TB_TAGS = {
    "episode_reward": "charts/episode_reward", "collisions": "charts/collisions",
    "epsilon": "charts/epsilon", "loss": "losses/td_loss", "learning_rate": "charts/learning_rate",
    "mean_q": "charts/mean_q", "value_mean": "charts/value_mean", "entropy": "charts/entropy",
    "approx_kl": "charts/approx_kl", "eval_reward": "eval/episode_reward",
    "eval_collisions": "eval/collisions", "eval_speed": "eval/avg_speed",
}
STATE_EVERY_S = 300.0
SELECTION_RULE = ("the latest evaluation that no other dominates (not worse in collisions nor "
                  "reward, better in one, beyond the paired family-wise 95 % interval); at the "
                  "end, kept only if it dominates the last networks on fresh selection-stream "
                  "episodes (training.selection)")
EVALS_DIR = "evals"
"""``checkpoints/evals/NNN``: the networks of every greedy evaluation, which ``best`` is picked
from (:mod:`training.selection`)."""
"""Seconds between two saves of the resumable state besides those at the evaluations."""


class StopRequested:
    """Set by SIGINT or SIGTERM while a run trains: the loops finish the step they are in, save a
    resumable state and return (a second signal while saving is ignored)."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        del frame
        if not self.requested:
            print(f"\n[train] {signal.Signals(signum).name}: saving a resumable state, then "
                  "stopping", file=sys.stderr, flush=True)
        self.requested = True

    def __enter__(self) -> StopRequested:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def check_out_folder(config: TrainConfig) -> None:
    """Refuse to touch an existing run folder unless ``--overwrite`` says so (``--resume``
    continues the run it names, in its own folder)."""
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if config.resume:
        return
    if out.is_dir() and any(out.iterdir()) and not config.overwrite:
        raise ValueError(
            f"--out {out} holds a run already; give --resume {out} to continue it or "
            "--overwrite to replace it"
        )


class Run:
    """One training run's folder, learner, replay and logs. Everything that can fail on the
    user's input (the folder, the resumed state, the warm start, the data) is checked before the
    folder is touched: see :func:`training.train.train`.

    ``env_config`` is the scenario the data comes from: the run's own (``--density``, ``--set``)
    for the in-process scenario, the recorded one for bags. ``state`` is a resumable state to
    continue from (:func:`training.state.load_state`), ``warm`` a checkpoint to start from.
    """

    def __init__(self, config: TrainConfig, spec: CavSpec, env_config: EnvConfig,
                 state: dict[str, Any] | None = None, warm: Checkpoint | None = None,
                 stop: StopRequested | None = None,
                 demonstrations: list[Episode] | None = None) -> None:
        self.config = config
        self.spec = spec
        self.method = method(config.variant)
        self.out = Path(config.out)
        if config.overwrite and self.out.is_dir() and not config.resume:
            shutil.rmtree(self.out)
        self.out.mkdir(parents=True, exist_ok=True)
        seed_everything(config.seed)
        self.env_config = env_config
        self.episode_steps = env_config.episode_steps
        self.learner_config: ConfigLike = self.method.config(
            **config.learner_overrides(self.episode_steps))
        self.device = resolve_device(config.device)
        self.learner: LearnerLike = self.method.build(
            self.learner_config, AgentNetConfig(obs_dim=spec.obs_dim), config.seed,
            device=self.device)
        if warm is not None:
            self.learner.agent.load_state_dict(warm.agent.state_dict())
            if warm.mixer_state and self.learner.mixer is not None:
                self.learner.mixer.load_state_dict(warm.mixer_state)
            self.learner.sync_targets()
        if config.init_from and state is None:
            self._start_from_rule()
        if config.init_bags and state is None:
            self._start_from_bags(demonstrations or [])
        self.replay = EpisodeReplay(config.buffer_episodes, seed=config.seed)
        self.stop = stop or StopRequested()
        self.selection: list[Evaluation] = []
        """The run's greedy evaluations so far, in order (:mod:`training.selection`)."""
        self.best_index: int | None = None
        """The evaluation whose networks ``checkpoints/best`` holds."""
        self.stored = 0
        """Episodes stored in the replay so far (in the loop's order)."""
        self._unsaved: list[Episode] = []
        self.elapsed_before = 0.0
        self.loop_state: dict[str, Any] = {}
        metrics_rows = 0
        if state is not None:
            self._restore(state)
            metrics_rows = int(state["metrics_rows"])
        self.schedule: dict[str, Any] = {}
        if isinstance(self.learner_config, LearnerConfig):
            self.schedule["planned"] = schedule_after(
                self.learner_config, config.updates_budget(self.episode_steps))
        self._write_config()
        self.metrics_rows = metrics_rows
        self._open_metrics(metrics_rows, resumed=state is not None)
        purge = int(state["env_steps"]) + 1 if state is not None else None
        self.tb = tensorboard_writer(self.out / "tb", purge)
        self.started = time.monotonic()
        self._last_state_save = self.started

    def _write_config(self) -> None:
        """``config.json``: the whole configuration, and for value methods the ``schedule``
        (:func:`~training.learner.schedule_after`): ``planned`` for the budget, and ``done``
        once the run has ended (:meth:`record_schedule`)."""
        document = {"train": asdict(self.config), "device": device_name(self.device),
                    "learner": self.learner_config.as_dict(),
                    "env": self.env_config.as_dict(), "spec": self.spec.as_dict()}
        if self.schedule:
            document["schedule"] = self.schedule
        (self.out / "config.json").write_text(json.dumps(document, indent=1))

    def record_schedule(self) -> None:
        """Add what the schedules did to ``config.json`` (the run has ended): the updates made,
        the optimiser's learning rate now and the target copies made."""
        if not isinstance(self.learner_config, LearnerConfig):
            return
        done = schedule_after(self.learner_config, self.learner.updates)
        done["lr_end"] = float(self.learner.optimizer.param_groups[0]["lr"])
        self.schedule["done"] = done
        self._write_config()

    def _start_from_rule(self) -> None:
        """``--init-from``: fit the learner to the rule (:mod:`training.imitate`), write
        ``init.json`` and ``checkpoints/init``."""
        # Here, not at the top: only a run that starts from a rule drives SUMO in the trainer's
        # own process (training.imitate loads libsumo).
        from training.imitate import start_from_rule

        config = self.config
        print(f"[train] starting from the rule {config.init_from}: {config.init_episodes} "
              f"demonstration episodes, {config.init_updates} fit steps", file=sys.stderr,
              flush=True)
        started = time.monotonic()
        init, fitted = start_from_rule(
            cast(Learner, self.learner), config.init_from, self.env_config, self.spec,
            config.seed, config.init_episodes, config.init_updates)
        report = self._dagger(init.as_dict(), fitted, margin_over_all=False)
        self._keep_init(report, started, {"init_from": config.init_from}, "the rule's")

    def _start_from_bags(self, episodes: list[Episode]) -> None:
        """``--init-bags``: fit the learner to the recorded episodes
        (:func:`training.imitate.start_from_bags`), write ``init.json`` and
        ``checkpoints/init``."""
        # Here, not at the top: training.imitate loads libsumo (sim_bridge.env), which only a run
        # that starts from a rule or from bags needs in the trainer's own process.
        from training.imitate import start_from_bags

        config = self.config
        print(f"[train] starting from {len(episodes)} recorded episodes under "
              f"{config.init_bags}: {config.init_updates} fit steps", file=sys.stderr, flush=True)
        started = time.monotonic()
        init, fitted = start_from_bags(cast(Learner, self.learner), episodes, self.spec,
                                       config.seed, config.init_updates, config.init_bags)
        report = self._dagger(init.as_dict(), fitted, margin_over_all=True)
        self._keep_init(report, started, {"init_bags": config.init_bags}, "the recorded")

    def _dagger(self, report: dict[str, Any], fitted: list[Episode],
                margin_over_all: bool) -> dict[str, Any]:
        """``--dagger``: rounds of DAgger after the start's fit (:mod:`training.dagger`), each
        round's measurement added to the start's ``report`` under ``dagger``."""
        config = self.config
        if not config.dagger:
            return report
        from training.dagger import DaggerRound, dagger  # libsumo: as the start's import

        def show(measured: DaggerRound) -> None:
            print(f"[train] dagger round {measured.round}/{config.dagger_rounds}: the network "
                  f"does what {config.dagger} would in {100 * measured.agreement:.2f} % of its "
                  f"own decisions (missed {100 * measured.missed_brakes:.1f} % of its brakes), "
                  f"{measured.collisions_per_episode:.2f} collisions/episode, "
                  f"reward {measured.reward_per_episode:.1f}", file=sys.stderr, flush=True)

        rounds = dagger(cast(Learner, self.learner), config.dagger, self.env_config, self.spec,
                        config.seed, fitted, config.dagger_rounds, config.dagger_episodes,
                        config.init_updates, margin_over_all, progress=show)
        return {**report, "dagger": {"teacher": config.dagger,
                                     "episodes_per_round": config.dagger_episodes,
                                     "updates_per_round": config.init_updates,
                                     "rounds": [r.as_dict() for r in rounds]}}

    def _keep_init(self, report: dict[str, Any], started: float, extra: dict[str, Any],
                   whose: str) -> None:
        """Write a start's ``init.json`` (with its wall time) and ``checkpoints/init``."""
        report["wall_s"] = time.monotonic() - started
        (self.out / "init.json").write_text(json.dumps(report, indent=1))
        self.save("init", 0, extra=extra)
        print(f"[train] the network takes {whose} action in "
              f"{100 * report['agreement_check']:.2f} % of held-out decisions "
              f"({report['wall_s']:.0f} s)", file=sys.stderr, flush=True)

    # ------------------------------------------------------------ logs
    def _open_metrics(self, keep_rows: int, resumed: bool) -> None:
        path = self.out / "metrics.csv"
        rows: list[list[str]] = []
        if resumed and path.is_file():
            with path.open(newline="") as existing:
                reader = list(csv.reader(existing))
            if reader and reader[0] != list(METRIC_FIELDS):
                raise ValueError(f"{path}: its columns are not this version's {METRIC_FIELDS}")
            rows = reader[1:1 + keep_rows]
            if len(rows) < keep_rows:
                raise ValueError(f"{path} holds {len(rows)} rows, the state counts {keep_rows}")
        self.csv_file = path.open("w", newline="")
        writer = csv.writer(self.csv_file)
        writer.writerow(METRIC_FIELDS)
        writer.writerows(rows)
        self.csv_file.flush()
        self.csv = csv.DictWriter(self.csv_file, fieldnames=METRIC_FIELDS)

    def log(self, row: dict[str, Any]) -> None:
        """One row of ``metrics.csv`` (``wall_s``: seconds the run has trained, over every
        resume) and its TensorBoard scalars."""
        row = {"wall_s": f"{self.wall_s():.3f}", **row}
        unknown = set(row) - set(METRIC_FIELDS)
        if unknown:
            raise KeyError(f"metrics.csv has no column(s) {sorted(unknown)}")
        self.csv.writerow({k: row.get(k, "") for k in METRIC_FIELDS})
        self.csv_file.flush()
        self.metrics_rows += 1
        step = int(row["env_steps"])
        for key, tag in TB_TAGS.items():
            if row.get(key, "") != "":
                self.tb.add_scalar(tag, float(row[key]), step)

    def wall_s(self) -> float:
        return self.elapsed_before + time.monotonic() - self.started

    def progress(self, env_steps: int, total: int, episode: int, extra: str) -> None:
        elapsed = time.monotonic() - self.started
        done_here = env_steps - int(self.loop_state.get("env_steps_at_start", 0))
        rate = done_here / elapsed if elapsed > 0 else 0.0
        eta = (total - env_steps) / rate if rate > 0 else float("inf")
        print(f"[train] {env_steps:,}/{total:,} steps ({100 * env_steps / total:5.1f} %), "
              f"episode {episode}, {rate:,.0f} steps/s, ETA {eta / 60:5.1f} min  {extra}",
              file=sys.stderr, flush=True)

    # ------------------------------------------------------------ checkpoints
    def save(self, name: str, env_steps: int, extra: dict[str, Any] | None = None,
             snapshot: Snapshot | None = None) -> Path:
        """Write checkpoint ``name`` of the learner's networks now, or of ``snapshot``."""
        agent, mixer = snapshot if snapshot is not None else (self.learner.agent,
                                                              self.learner.mixer)
        return save_checkpoint(
            self.out / "checkpoints" / name, agent, mixer,
            variant=self.config.variant, steps=env_steps, seed=self.config.seed,
            spec=self.spec, extra=extra,
        )

    def snapshot(self) -> Snapshot:
        """A frozen copy of the agent network and the mixer (what an evaluation judges while
        the learner moves on)."""
        mixer = self.learner.mixer
        return copy.deepcopy(self.learner.agent), copy.deepcopy(mixer) if mixer else None

    def snapshot_from(self, state: dict[str, Any]) -> Snapshot:
        """A snapshot rebuilt from :func:`snapshot_state` (a resumed evaluation's networks)."""
        agent, mixer = self.snapshot()
        agent.load_state_dict(state["agent"])
        if mixer is not None:
            mixer.load_state_dict(state["mixer"])
        return agent, mixer

    def judge(self, records: list[dict[str, Any]], env_steps: int,
              snapshot: Snapshot) -> dict[str, Any]:
        """The figures of greedy episodes on the selection seeds. The snapshot is kept as
        ``checkpoints/evals/NNN`` (NNN: the evaluation's index), and ``checkpoints/best``
        becomes the evaluation :func:`~training.selection.select_best` proposes among all so
        far (the latest that no other dominates); :func:`training.confirm.finish_selection`
        confirms it at the end."""
        records = sorted(records, key=lambda r: int(r["seed"]))
        seeds = [int(r["seed"]) for r in records]
        evaluation = Evaluation(
            len(self.selection), env_steps, tuple(seeds),
            tuple(float(r["collisions"]) for r in records),
            tuple(float(r["episode_reward"]) for r in records))
        self.selection.append(evaluation)
        result: dict[str, Any] = {
            "eval_seeds": f"{seeds[0]}-{seeds[-1]}", "eval_reward": evaluation.mean_reward,
            "eval_collisions": evaluation.mean_collisions,
            "eval_speed": float(np.mean([r["avg_speed_mps"] for r in records])),
        }
        name = f"{EVALS_DIR}/{evaluation.index:03d}"
        self.save(name, env_steps, extra={"eval": {**result, "index": evaluation.index}},
                  snapshot=snapshot)
        best = select_best(self.selection)
        write_selection(self.out, self.selection, best)
        if best.index != self.best_index:
            self.best_index = best.index
            copy_best(self.out, best.index)
        return result

    # ------------------------------------------------------------ replay and state
    def store(self, episode: Episode) -> None:
        """Add ``episode`` to the replay (and to the next state's replay chunk)."""
        self.replay.add(episode)
        self._unsaved.append(episode)
        self.stored += 1

    def state_due(self) -> bool:
        """Whether the periodic state save is due (or a stop was asked for)."""
        return self.stop.requested or time.monotonic() - self._last_state_save >= STATE_EVERY_S

    def save_state(self, env_steps: int, loop: dict[str, Any], replay_chunks: bool = True) -> None:
        """Write the resumable state: the learner, the replay (its new episodes as a chunk,
        unless ``replay_chunks`` is off: a replay the loop refills itself, from bags) and its
        sampler, the evaluations so far and the best's index, the rows logged, and ``loop``'s
        own counters."""
        if replay_chunks and self._unsaved:
            write_replay_chunk(self.out / REPLAY_DIR, self.stored - len(self._unsaved),
                               self._unsaved)
            self._unsaved = []
        prune_replay_chunks(self.out / REPLAY_DIR, self.stored, self.config.buffer_episodes)
        save_state(self.out, {
            "learner": self.learner.state_dict(), "replay_rng": self.replay.rng_state,
            "stored": self.stored, "best_index": self.best_index,
            "selection": [e.as_dict() for e in self.selection],
            "metrics_rows": self.metrics_rows, "env_steps": env_steps,
            "wall_s": self.wall_s(), "torch_rng": torch.get_rng_state(),
            "variant": self.config.variant, "loop": loop, "replay_chunks": replay_chunks,
        })
        self.tb.flush()
        self._last_state_save = time.monotonic()

    def _restore(self, state: dict[str, Any]) -> None:
        if state["variant"] != self.config.variant:
            raise ValueError(f"the state is of a {state['variant']} run, not {self.config.variant}")
        self.learner.load_state_dict(state["learner"])
        self.replay.rng_state = state["replay_rng"]
        self.stored = int(state["stored"])
        if state["replay_chunks"]:
            self.replay.episodes = read_replay_chunks(self.out / REPLAY_DIR, self.stored,
                                                      self.config.buffer_episodes)
        self.selection = [Evaluation.from_dict(e) for e in state.get("selection", [])]
        best_index = state.get("best_index")
        self.best_index = None if best_index is None else int(best_index)
        self.elapsed_before = float(state["wall_s"])
        torch.set_rng_state(state["torch_rng"])
        self.loop_state = dict(state["loop"])
        self.loop_state["env_steps_at_start"] = int(state["env_steps"])

    def close(self) -> None:
        self.tb.close()
        self.csv_file.close()
        plot_learning_curve(self.out / "metrics.csv", self.out / "learning_curve.png",
                            title=f"{self.config.variant}, {self.config.density:g} veh/h/lane")


def write_selection(out: Path, evaluations: list[Evaluation], best: Evaluation,
                    confirmation: dict[str, Any] | None = None) -> None:
    """``selection.json``: every evaluation so far (its means, the evaluations that dominate it,
    and its per-episode figures, which :func:`training.confirm.finish_selection` reads), the
    one ``best`` holds, the rule's proposal and, once the run has ended, its ``confirmation``
    (:func:`training.confirm.finish_selection`)."""
    beaten = dominators(evaluations)
    rows = [{"index": e.index, "env_steps": e.env_steps, "episodes": len(e.seeds),
             "mean_collisions": e.mean_collisions, "mean_reward": e.mean_reward,
             "dominated_by": beaten[e.index], "per_episode": e.as_dict()}
            for e in evaluations]
    document: dict[str, Any] = {
        "rule": SELECTION_RULE, "best_index": best.index, "best_env_steps": best.env_steps,
        "proposed_index": select_best(evaluations, beaten).index, "evaluations": rows}
    if confirmation is not None:
        document["confirmation"] = confirmation
    (out / "selection.json").write_text(json.dumps(document, indent=1))


def copy_best(out: Path, index: int) -> None:
    """Make ``checkpoints/best`` a copy of evaluation ``index``'s networks (replacing it)."""
    folder = out / "checkpoints"
    staging = folder / "best.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(folder / EVALS_DIR / f"{index:03d}", staging)
    shutil.rmtree(folder / "best", ignore_errors=True)
    staging.rename(folder / "best")


def resumable_state(path: Path) -> tuple[Path, dict[str, Any]]:
    """The run folder ``path`` names (itself, or the run of a checkpoint folder inside it) and
    its resumable state; ``ValueError`` naming what is missing."""
    path = Path(path)
    run_dir = path
    if (path / "meta.json").is_file() and path.parent.name == "checkpoints":
        run_dir = path.parent.parent
    hint = ("; to start a new run from a checkpoint's weights, give it to --warm-start "
            "instead")
    if not (run_dir / "config.json").is_file():
        raise ValueError(f"--resume {path}: not a run folder (no config.json){hint}")
    try:
        return run_dir, load_state(run_dir)
    except StateError as exc:
        raise StateError(f"--resume {path}: {exc}{hint}") from None


def stored_config(run_dir: Path) -> dict[str, Any]:
    """The :class:`TrainConfig` fields a run folder's ``config.json`` records, in this version's
    names: a run started before ``road_side`` existed has its deprecated ``--set`` names mapped
    and ran its warm-up with SUMO's drivers (``warmup_driver=sumo``), which its resumption
    keeps."""
    document = json.loads((run_dir / "config.json").read_text())
    train = dict(document["train"])
    if isinstance(train.get("env"), dict):
        legacy = "road_side" not in document.get("env", {})
        train["env"] = (recorded_values(train["env"]) if legacy
                        else map_deprecated(train["env"], notice=False))
    return train


def snapshot_state(snapshot: Snapshot) -> dict[str, Any]:
    agent, mixer = snapshot
    return {"agent": agent.state_dict(), "mixer": mixer.state_dict() if mixer else None}


def seed_everything(seed: int) -> None:
    """The one seeding block: Python, NumPy and torch here; SUMO per episode from its seed."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class _NoTensorBoard:
    """The writer where TensorBoard is not installed (a lean training install, e.g. a GPU
    machine without the full stack): ``metrics.csv`` holds every figure anyway."""

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        del tag, value, step

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def tensorboard_writer(folder: Path, purge_step: int | None) -> Any:
    """TensorBoard's ``SummaryWriter`` on ``folder`` (``purge_step``: drop events at or after it,
    a resumed run's), or a writer that writes nothing, with a note, if TensorBoard is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        print("[train] TensorBoard is not installed: no tb/ events (metrics.csv has every "
              "figure)", file=sys.stderr)
        return _NoTensorBoard()
    return SummaryWriter(str(folder), purge_step=purge_step)


def plot_learning_curve(csv_path: Path, png_path: Path, title: str) -> Path | None:
    """PNG of a run: episode reward and collisions against environment steps (a moving mean
    over 50 episodes) with the greedy evaluations marked; ``None`` (with a note) where
    matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        print(f"[train] matplotlib is not installed: no {png_path.name}", file=sys.stderr)
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(csv_path.open()))
    if not rows or all(r.get("episode_reward", "") == "" for r in rows):
        return None

    def series(key: str) -> tuple[np.ndarray, np.ndarray]:
        pts = [(float(r["env_steps"]), float(r[key])) for r in rows if r.get(key, "") != ""]
        return (np.array([p[0] for p in pts]), np.array([p[1] for p in pts])) if pts else (
            np.zeros(0), np.zeros(0))

    def smooth(values: np.ndarray, width: int = 50) -> np.ndarray:
        if len(values) < 2:
            return values
        cumsum = np.cumsum(np.insert(values, 0, 0.0))
        w = np.minimum(np.arange(1, len(values) + 1), width)
        return (cumsum[1:] - cumsum[np.arange(len(values)) + 1 - w]) / w

    fig, (ax_r, ax_c) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, key, eval_key, label in ((ax_r, "episode_reward", "eval_reward", "episode reward"),
                                     (ax_c, "collisions", "eval_collisions", "collisions")):
        x, y = series(key)
        ax.plot(x, y, color="0.8", linewidth=0.6)
        ax.plot(x, smooth(y), label="training (moving mean of 50)")
        ex, ey = series(eval_key)
        ax.plot(ex, ey, "o-", label="greedy evaluation (selection seeds)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax_r.legend()
    ax_c.set_xlabel("environment steps")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path
