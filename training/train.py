"""``cav-train``: learn the agent network and the mixer, from the in-process scenario or from bags.

``--source sim``: ``--workers`` collector processes (libsumo runs one simulation per process; Ray
actors with ``--ray [ADDRESS]``) run the scenario with the agent network, epsilon-greedy (epsilon
1.0 -> 0.05 over 100,000 steps), and send back whole episodes while the learner updates: one
update per ``--episodes-per-update`` episodes received once ``min(batch_size, 8)`` are stored,
with the collectors' weights refreshed every ``--weights-every`` updates (see :func:`train_sim`).
Evaluations run in the collectors too. ``--steps`` is the budget of
environment steps (the paper: 1.5 M). ``--source bags``: every bag under ``--bags`` is decoded
(fallback steps are kept out of the loss), and ``--steps`` worth of episodes (steps / 200 updates)
are trained on; an unreadable bag is named and skipped, or stops the run with ``--strict``.

Each run folder holds ``config.json`` (the whole config), ``metrics.csv`` and TensorBoard scalars
(``charts/episode_reward``, ``charts/collisions``, ``losses/td_loss``, ``charts/epsilon``,
``charts/learning_rate``, ``charts/mean_q``, ``eval/*``), greedy evaluations on held-out seeds,
and the checkpoints ``checkpoints/last`` and ``checkpoints/best`` (the paper's rule: fewest
collisions, then highest reward, over the evaluation episodes).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import random
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cav_core.spec import CavSpec
from cav_nodes.agent_net import AgentNetConfig, AgentNetwork
from cav_nodes.checkpoint import Checkpoint, save_checkpoint
from msgs_schema.episode import Episode
from sim_bridge.config import EnvConfig, parse_overrides
from training.collect import (
    CollectorPool,
    CollectorSpec,
    Job,
    Result,
    make_pool,
    seed_blocks,
)
from training.learner import VARIANTS as VALUE_VARIANTS
from training.learner import Learner, LearnerConfig
from training.ppo import PPO_VARIANTS, PPOConfig, PPOLearner
from training.replay import EpisodeReplay

VARIANTS = (*VALUE_VARIANTS, *PPO_VARIANTS)
"""Every ``--variant``: the value-decomposition ones (:mod:`training.learner`) and PPO's
(:mod:`training.ppo`, on policy: :mod:`training.on_policy`)."""

Snapshot = tuple[AgentNetwork, Any]
"""A frozen copy of the agent network and the mixer (``None`` for IQL)."""
EVAL_SEED_BASE = 1_000_000
"""Held-out evaluation seeds start here; training episodes use ``seed * 100_000 + k``."""
LR_DECAYS_OVER_BUDGET = 509
"""0.991 ** 509 = 1 %: the learning rate's decay period is set so the budget spans this many."""


@dataclass
class TrainConfig:
    """Everything a run depends on (written to ``config.json``)."""

    variant: str = "qmix"
    """qmix (the paper's), qmix-original, vdn, iql, mappo or ippo."""
    source: str = "sim"
    """sim (in-process scenario workers) or bags (recorded by the stack)."""
    bags: str = ""
    steps: int = 1_500_000
    """Environment-step budget (sim) or data budget (bags: steps / 200 updates)."""
    seed: int = 0
    out: str = "runs/qmix"
    density: float = 150.0
    workers: int = 2
    """Collectors (sim): local processes, or Ray actors with ``ray``."""
    ray: str | None = None
    """Run the collectors as Ray actors: ``""`` on a local Ray instance, else the address of an
    existing cluster (``HEAD:6379`` or ``auto``); ``None``: local processes."""
    weights_every: int = 1
    """K: updates between two publications of the learner's weights to the collectors."""
    batch_size: int = 64
    buffer_episodes: int = 5000
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_anneal_steps: int = 100_000
    episodes_per_update: int = 2
    """Episodes collected between two updates (pymarl's parallel runner: one update per batch of
    episodes from its workers); 2 = one per episode of each of the 2 default workers."""
    eval_every_episodes: int = 200
    eval_episodes: int = 10
    strict: bool = False
    resume: str = ""
    """A checkpoint folder to start from (agent and, if present, mixer weights); also what lets
    ``--out`` name an existing run folder (the run continues it: rows are appended)."""
    overwrite: bool = False
    """Replace an existing ``--out`` run folder (without it, or ``--resume``, it is refused)."""
    epsilon: float | None = None
    """Fixed exploration instead of the annealing schedule (e.g. for resumed rounds)."""
    learner: dict[str, Any] = field(default_factory=dict)
    """Overrides of :class:`LearnerConfig` fields."""
    env: dict[str, Any] = field(default_factory=dict)
    """``--set`` overrides of the environment's config, on every path: the training scenario
    (sim), the configuration bags are checked against (bags; a contradiction is an error), and the
    evaluations, which run the same scenario with ``terminate_on_collision`` off."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"--variant {self.variant!r} must be one of {VARIANTS}")
        if self.source not in ("sim", "bags"):
            raise ValueError(f"--source {self.source!r} must be sim or bags")
        if self.source == "bags" and not self.bags:
            raise ValueError("--source bags needs --bags DIR")
        if self.source == "bags" and self.variant in PPO_VARIANTS:
            raise ValueError(f"--variant {self.variant} learns on policy, from its own rollouts: "
                             "--source bags is for the value-based variants")
        if self.steps < 1 or self.workers < 1 or self.batch_size < 1 or self.weights_every < 1:
            raise ValueError("--steps, --workers, --batch-size and --weights-every must be >= 1")
        if self.seed < 0:
            raise ValueError(f"--seed {self.seed} must be >= 0")
        if self.episodes_per_update < 1 or self.eval_episodes < 1 or self.eval_every_episodes < 0:
            raise ValueError(
                f"--episodes-per-update {self.episodes_per_update} and --eval-episodes "
                f"{self.eval_episodes} must be >= 1, --eval-every {self.eval_every_episodes} >= 0"
            )
        lr = self.learner.get("lr", 1.0)
        if not (isinstance(lr, (int, float)) and lr > 0.0):
            raise ValueError(f"--lr {lr} must be > 0")
        if self.epsilon is not None and not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"--epsilon {self.epsilon} must be in [0, 1]")
        if self.epsilon_anneal_steps < 1:
            raise ValueError(f"--epsilon-anneal-steps {self.epsilon_anneal_steps} must be >= 1")
        EnvConfig.from_kwargs(density=self.density, **self.env)  # unknown or bad --set values
        self.check_learner_overrides()

    def check_learner_overrides(self) -> None:
        """Refuse ``learner`` overrides the variant's config does not have, naming them."""
        if self.variant in PPO_VARIANTS:
            PPOConfig.for_variant(self.variant, **self.learner)
            return
        known = {f.name for f in fields(LearnerConfig)}
        unknown = sorted(set(self.learner) - known)
        if unknown:
            raise ValueError(f"unknown {self.variant} setting(s) {unknown}; known: "
                             f"{sorted(known - {'variant'})}")
        LearnerConfig.for_variant(self.variant, **self.learner)

    @property
    def env_config(self) -> EnvConfig:
        """The scenario of the run (``--density`` and ``--set``)."""
        return EnvConfig.from_kwargs(density=self.density, **self.env)

    @property
    def eval_config(self) -> EnvConfig:
        """The evaluations' scenario: the run's, episodes never cut short at a collision (so the
        figures compare across runs)."""
        return EnvConfig.from_kwargs(
            density=self.density, **{**self.env, "terminate_on_collision": False}
        )


def seed_everything(seed: int) -> None:
    """The one seeding block: Python, NumPy and torch here; SUMO per episode from its seed."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def epsilon_at(config: TrainConfig, steps: int) -> float:
    if config.epsilon is not None:
        return config.epsilon
    frac = min(1.0, steps / max(1, config.epsilon_anneal_steps))
    return config.epsilon_start + frac * (config.epsilon_end - config.epsilon_start)


# ---------------------------------------------------------------------- sim collection
def _target_updates(config: TrainConfig, episodes: int) -> int:
    """Updates the recipe makes after ``episodes`` episodes: one per ``episodes_per_update``
    episodes once the replay holds ``min(batch_size, 8)`` (the same count as a loop that stops
    collection during each update)."""
    warm = min(config.batch_size, 8)
    epu = config.episodes_per_update
    return max(0, episodes // epu - (warm - 1) // epu)


def _weights(agent: AgentNetwork) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in agent.state_dict().items()}


# ---------------------------------------------------------------------- the run
def check_out_folder(config: TrainConfig) -> None:
    """Refuse to touch an existing run folder unless ``--resume`` or ``--overwrite`` says so."""
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (config.resume or config.overwrite):
        raise ValueError(
            f"--out {out} holds a run already; give --resume CHECKPOINT to continue it or "
            "--overwrite to replace it"
        )


def sim_spec(config: TrainConfig) -> CavSpec:
    """The spec of the run's scenario (generates its files, cached)."""
    from sim_bridge.env import spec_for
    from sim_bridge.scenario import generate

    env = config.env_config
    return spec_for(env, generate(env.scenario, step_length_s=env.step_length_s))


class Run:
    """One training run's folder, learner, replay and logs. Everything that can fail on the
    user's input (the folder, the resumed checkpoint, the data) is checked before the folder is
    touched: see :func:`main`."""

    def __init__(
        self, config: TrainConfig, spec: CavSpec, resume: Checkpoint | None = None
    ) -> None:
        self.config = config
        self.spec = spec
        self.out = Path(config.out)
        if config.overwrite and self.out.is_dir() and not config.resume:
            shutil.rmtree(self.out)
        self.out.mkdir(parents=True, exist_ok=True)
        seed_everything(config.seed)
        self.env_config = config.env_config
        self.episode_steps = self.env_config.episode_steps
        learner_overrides = dict(config.learner)
        agent_config = AgentNetConfig(obs_dim=spec.obs_dim)
        self.learner_config: LearnerConfig | PPOConfig
        self.learner: Learner | PPOLearner
        if config.variant in PPO_VARIANTS:
            rollout = int(learner_overrides.get("rollout_episodes", PPOConfig.rollout_episodes))
            learner_overrides.setdefault(
                "total_rollouts", max(1, math.ceil(config.steps / self.episode_steps / rollout)))
            self.learner_config = PPOConfig.for_variant(config.variant, **learner_overrides)
            self.learner = PPOLearner(self.learner_config, agent_config, seed=config.seed)
        else:
            episodes_budget = max(
                1, config.steps // self.episode_steps // config.episodes_per_update)
            learner_overrides.setdefault(
                "lr_decay_period", max(1, episodes_budget // LR_DECAYS_OVER_BUDGET)
            )
            self.learner_config = LearnerConfig.for_variant(config.variant, **learner_overrides)
            self.learner = Learner(self.learner_config, agent_config, seed=config.seed)
        if resume is not None:
            self.learner.agent.load_state_dict(resume.agent.state_dict())
            if resume.mixer_state and self.learner.mixer is not None:
                self.learner.mixer.load_state_dict(resume.mixer_state)
            self.learner.sync_targets()
        self.replay = EpisodeReplay(config.buffer_episodes, seed=config.seed)
        (self.out / "config.json").write_text(json.dumps(
            {"train": asdict(config), "learner": self.learner_config.as_dict(),
             "env": self.env_config.as_dict(), "spec": spec.as_dict()}, indent=1))
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.out / "tb"))
        metrics = self.out / "metrics.csv"
        append = bool(config.resume) and metrics.exists() and metrics.stat().st_size > 0
        self.csv_file = metrics.open("a" if append else "w", newline="")
        fields = [
            "episode", "env_steps", "updates", "episode_reward", "collisions", "epsilon",
            "loss", "learning_rate", "mean_q", "eval_reward", "eval_collisions", "eval_speed",
            "wall_s",
        ]
        if append:  # a resumed run keeps the columns its file has
            with metrics.open(newline="") as existing:
                fields = next(csv.reader(existing), fields)
        self.csv = csv.DictWriter(self.csv_file, fieldnames=fields)
        if not append:
            self.csv.writeheader()
        self.best: tuple[float, float] | None = None
        self.started = time.monotonic()

    def log(self, row: dict[str, Any]) -> None:
        """One row of ``metrics.csv`` (``wall_s``: seconds since the run started) and its
        TensorBoard scalars."""
        row = {"wall_s": f"{time.monotonic() - self.started:.3f}", **row}
        self.csv.writerow({k: row.get(k, "") for k in self.csv.fieldnames})
        self.csv_file.flush()
        step = int(row["env_steps"])
        for key, tag in (("episode_reward", "charts/episode_reward"),
                         ("collisions", "charts/collisions"), ("epsilon", "charts/epsilon"),
                         ("loss", "losses/td_loss"), ("learning_rate", "charts/learning_rate"),
                         ("mean_q", "charts/mean_q"), ("eval_reward", "eval/episode_reward"),
                         ("eval_collisions", "eval/collisions"), ("eval_speed", "eval/avg_speed")):
            if row.get(key, "") != "":
                self.tb.add_scalar(tag, float(row[key]), step)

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

    def judge(self, records: list[dict[str, Any]], env_steps: int,
              snapshot: Snapshot) -> dict[str, float]:
        """The figures of greedy episodes on held-out seeds; keeps ``snapshot`` as the best
        checkpoint if it is (fewest collisions, then highest reward)."""
        result = {
            "eval_reward": float(np.mean([r["episode_reward"] for r in records])),
            "eval_collisions": float(np.mean([r["collisions"] for r in records])),
            "eval_speed": float(np.mean([r["avg_speed_mps"] for r in records])),
        }
        key = (-result["eval_collisions"], result["eval_reward"])
        if self.best is None or key > self.best:
            self.best = key
            self.save("best", env_steps, extra={"eval": result}, snapshot=snapshot)
        return result

    def progress(self, env_steps: int, total: int, episode: int, extra: str) -> None:
        elapsed = time.monotonic() - self.started
        rate = env_steps / elapsed if elapsed > 0 else 0.0
        eta = (total - env_steps) / rate if rate > 0 else float("inf")
        print(f"[train] {env_steps:,}/{total:,} steps ({100 * env_steps / total:5.1f} %), "
              f"episode {episode}, {rate:,.0f} steps/s, ETA {eta / 60:5.1f} min  {extra}",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        self.tb.close()
        self.csv_file.close()
        plot_learning_curve(self.out / "metrics.csv", self.out / "learning_curve.png",
                            title=f"{self.config.variant}, {self.config.density:g} veh/h/lane")


def plot_learning_curve(csv_path: Path, png_path: Path, title: str) -> Path | None:
    """PNG of a run: episode reward and collisions against environment steps (a moving mean
    over 50 episodes) with the greedy evaluations marked."""
    rows = list(csv.DictReader(csv_path.open()))
    if not rows or rows[0].get("episode_reward", "") == "":
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
        ax.plot(ex, ey, "o-", label="greedy evaluation (held-out seeds)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax_r.legend()
    ax_c.set_xlabel("environment steps")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path


JOBS_AHEAD = 2
"""Train jobs queued per collector, so that none idles while the learner updates."""


@dataclass
class _Evaluation:
    """An evaluation under way: its figures arrive in parts, one per collector."""

    episode: int
    env_steps: int
    updates: int
    snapshot: Snapshot
    parts: int
    records: list[dict[str, Any]] = field(default_factory=list)


class OverlappedLoop:
    """Collection and learning at once: collectors keep filling the replay while the learner
    updates (see :func:`train_sim`)."""

    def __init__(self, run: Run, pool: CollectorPool) -> None:
        self.run = run
        self.cfg = run.config
        self.pool = pool
        self.version = 0
        self.weights = _weights(run.learner.agent)
        self.collector_version = [-1] * pool.size
        self.train_in_flight = [0] * pool.size
        self.issued = self.episodes = self.env_steps = 0
        self.stats: dict[str, float] = {}
        self.evaluations: dict[int, _Evaluation] = {}
        self.next_tag = 0
        self.last_evaluated = -1
        self.learn_s = 0.0

    # ------------------------------------------------------------ jobs out
    def _submit(self, index: int, job: Job) -> None:
        stale = self.collector_version[index] != self.version
        self.pool.submit(index, job, self.weights if stale else None)
        self.collector_version[index] = self.version

    def _publish(self) -> None:
        """A new weights version: jobs issued from now on run with the learner's weights."""
        self.version += 1
        self.weights = _weights(self.run.learner.agent)

    def _top_up(self) -> None:
        """Issue train jobs: at most ``JOBS_AHEAD`` per collector, within the step budget, and
        at most ``JOBS_AHEAD`` per collector ahead of what the updates have consumed (so a slow
        learner makes the collectors wait instead of changing the updates-per-episode ratio)."""
        cfg = self.cfg
        ahead = JOBS_AHEAD * self.pool.size
        for index in range(self.pool.size):
            while self.train_in_flight[index] < JOBS_AHEAD:
                in_flight = sum(self.train_in_flight)
                if self.env_steps + in_flight * self.run.episode_steps >= cfg.steps:
                    return
                consumed = self.run.learner.updates * cfg.episodes_per_update
                if self.issued >= min(cfg.batch_size, 8) + consumed + ahead:
                    return
                self._submit(index, Job("train", cfg.seed * 100_000 + self.issued,
                                        self.version, epsilon=epsilon_at(cfg, self.env_steps)))
                self.issued += 1
                self.train_in_flight[index] += 1

    def _start_evaluation(self) -> None:
        """Greedy episodes on the held-out seeds with the weights of now, split over the
        collectors; the last checkpoint is written now."""
        self._publish()
        run, cfg = self.run, self.cfg
        run.save("last", self.env_steps)
        self.last_evaluated = self.episodes
        blocks = seed_blocks(EVAL_SEED_BASE, cfg.eval_episodes, self.pool.size)
        tag = self.next_tag
        self.next_tag += 1
        self.evaluations[tag] = _Evaluation(self.episodes, self.env_steps, run.learner.updates,
                                            run.snapshot(), len(blocks))
        for index, (first, count) in enumerate(blocks):
            self._submit(index, Job("eval", first, self.version, count=count, tag=tag))

    # ------------------------------------------------------------ results in
    def _receive(self, index: int, result: Result) -> None:
        if result.job.kind == "eval":
            self._receive_evaluation(result)
            return
        run, cfg = self.run, self.cfg
        self.train_in_flight[index] -= 1
        episode, summary = result.episode, result.summary
        run.replay.add(episode)
        self.env_steps += episode.length
        self.episodes += 1
        self._learn()
        run.log({"episode": self.episodes, "env_steps": self.env_steps,
                 "updates": run.learner.updates, "episode_reward": summary["episode_reward"],
                 "collisions": summary["collisions"],
                 "epsilon": epsilon_at(cfg, self.env_steps),
                 "loss": self.stats.get("loss", ""), "learning_rate": self.stats.get("lr", ""),
                 "mean_q": self.stats.get("q_taken_mean", "")})
        if cfg.eval_every_episodes and self.episodes % cfg.eval_every_episodes == 0:
            self._start_evaluation()
        if self.episodes % 20 == 0:
            run.progress(self.env_steps, cfg.steps, self.episodes,
                         f"reward {summary['episode_reward']:.1f}, "
                         f"collisions {summary['collisions']}, {run.learner.updates} updates")

    def _receive_evaluation(self, result: Result) -> None:
        evaluation = self.evaluations[result.job.tag]
        evaluation.records += result.records
        evaluation.parts -= 1
        if evaluation.parts:
            return
        del self.evaluations[result.job.tag]
        records = sorted(evaluation.records, key=lambda r: r["seed"])
        figures = self.run.judge(records, evaluation.env_steps, evaluation.snapshot)
        self.run.log({"episode": evaluation.episode, "env_steps": evaluation.env_steps,
                      "updates": evaluation.updates, **figures})

    def _learn(self) -> None:
        """One update if the recipe's count is ahead of the learner's."""
        run, cfg = self.run, self.cfg
        learner = run.learner
        assert isinstance(learner, Learner)  # the value-based variants' loop
        if learner.updates < _target_updates(cfg, self.episodes):
            start = time.perf_counter()
            self.stats = learner.update(run.replay.sample(cfg.batch_size))
            self.learn_s += time.perf_counter() - start
            if run.learner.updates % cfg.weights_every == 0:
                self._publish()

    # ------------------------------------------------------------ the loop
    def run_all(self) -> None:
        """Until the budget is collected, learned from and evaluated."""
        while True:
            self._top_up()
            behind = self.run.learner.updates < _target_updates(self.cfg, self.episodes)
            if not (sum(self.train_in_flight) or self.evaluations or behind):
                break  # nothing was issued: the budget is spent (the throttle implies behind)
            for index, result in self.pool.poll(0.0 if behind else 0.05):
                self._receive(index, result)
            self._learn()
        if self.last_evaluated != self.episodes:
            self._start_evaluation()  # the final one
        while self.evaluations:
            for index, result in self.pool.poll(0.05):
                self._receive(index, result)


def train_sim(run: Run) -> None:
    """Train from the in-process scenario with ``--workers`` collectors (local processes, or Ray
    actors with ``--ray``) and the learner overlapped.

    The learner makes the recipe's updates (one per ``episodes_per_update`` episodes received)
    while the collectors run episodes: each collector holds up to :data:`JOBS_AHEAD` jobs, and
    no job is issued more than ``JOBS_AHEAD * workers`` episodes ahead of what the updates have
    consumed. Every ``weights_every`` (K) updates the learner publishes its weights; a job runs
    with the newest weights when it is issued. An episode therefore comes from a policy at most
    ``K - 1 + JOBS_AHEAD * workers / episodes_per_update`` updates behind the learner (2 with
    the defaults, against 0-1 for a loop that stops collecting during updates): QMIX learns off
    policy from a replay of 5,000 episodes, so this lag is far smaller than the replay's own, and
    it changes the exploration data only through the epsilon schedule, which follows the steps
    received. Evaluations (greedy, held-out seeds) run in the collectors with a snapshot of the
    networks; the best checkpoint is that snapshot.
    """
    cfg = run.config
    if cfg.variant in PPO_VARIANTS:
        from training.on_policy import train_on_policy

        train_on_policy(run)
        return
    pool = make_pool(cfg.workers, CollectorSpec(cfg.density, dict(cfg.env),
                                                run.learner.agent.config.as_dict()), cfg.ray)
    loop = OverlappedLoop(run, pool)
    try:
        loop.run_all()
    finally:
        pool.close()
    run.save("last", loop.env_steps)
    elapsed = time.monotonic() - run.started
    print(f"[train] {loop.env_steps:,} steps, {loop.episodes} episodes, "
          f"{run.learner.updates} updates in {elapsed:.1f} s: "
          f"{loop.env_steps / max(elapsed, 1e-9):,.0f} steps/s end to end, learner busy "
          f"{100 * loop.learn_s / max(elapsed, 1e-9):.0f} %", file=sys.stderr, flush=True)


def load_bags(config: TrainConfig) -> tuple[list[Episode], CavSpec]:
    """Every readable episode under ``--bags`` and the one spec they were recorded with (a bag
    without a spec is decoded with the configuration of the command line, with a warning)."""
    from training.bags import BagError, read_bags

    contents = read_bags(Path(config.bags), strict=config.strict,
                         overrides={"density": config.density, **config.env})
    contents = [c for c in contents if c.episodes]
    if not contents:
        raise BagError(f"no readable episode under {config.bags}")
    spec = contents[0].spec
    for other in contents[1:]:
        if other.spec != spec:
            raise BagError(f"the bags under {config.bags} were recorded with different specs: "
                           f"{'; '.join(spec.differences(other.spec))}")
    return [ep for c in contents for ep in c.episodes], spec


def train_bags(run: Run, episodes: list[Episode]) -> None:
    """Updates on recorded episodes (fallback steps are kept out of the loss): ``--steps`` worth
    of data, one update per episode length."""
    cfg = run.config
    for ep in episodes:
        run.replay.add(ep)
    data_steps = sum(ep.length for ep in episodes)
    print(f"[train] {len(episodes)} episodes ({data_steps} steps, "
          f"{int(sum(ep.fallback.sum() for ep in episodes))} fallback slot-steps) from {cfg.bags}",
          file=sys.stderr)
    updates = max(1, cfg.steps // run.episode_steps)
    learner = run.learner
    assert isinstance(learner, Learner)  # PPO variants are refused for bags by TrainConfig
    for k in range(updates):
        stats = learner.update(run.replay.sample(cfg.batch_size))
        run.log({"episode": k + 1, "env_steps": (k + 1) * run.episode_steps,
                 "updates": run.learner.updates, "loss": stats["loss"],
                 "learning_rate": stats["lr"], "mean_q": stats["q_taken_mean"]})
    run.save("last", data_steps)
    run.save("best", data_steps)


def parse_learner_overrides(items: list[str]) -> dict[str, Any]:
    """``NAME=VALUE`` pairs of ``--learner-set``, read as ``--set`` reads them, a list becoming a
    tuple. Names are checked against the variant's config when the run is built."""
    return {name: tuple(value) if isinstance(value, list) else value
            for name, value in parse_overrides(items, "--learner-set").items()}


def parse_args(argv: list[str] | None) -> TrainConfig:
    parser = argparse.ArgumentParser(prog="cav-train", description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default="qmix", help=f"one of {', '.join(VARIANTS)}")
    parser.add_argument("--source", default="sim", help="sim or bags")
    parser.add_argument("--bags", default="")
    parser.add_argument("--steps", type=int, default=1_500_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/qmix")
    parser.add_argument("--density", type=float, default=150.0)
    parser.add_argument("--workers", type=int, default=2, help="collectors (sim)")
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help="run the collectors as Ray actors: on a local Ray instance, or on "
                             "the cluster at ADDRESS (HEAD:6379 or auto)")
    parser.add_argument("--weights-every", type=int, default=1, metavar="K",
                        help="updates between two weight refreshes of the collectors")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--episodes-per-update", type=int, default=2)
    parser.add_argument("--eval-every", type=int, default=200, help="episodes (0: only at end)")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--strict", action="store_true", help="stop at an unreadable bag")
    parser.add_argument("--resume", default="",
                        help="checkpoint folder to start from (continues an existing --out)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out run folder")
    parser.add_argument("--epsilon", type=float, default=None, help="fixed exploration")
    parser.add_argument("--epsilon-anneal-steps", type=int, default=100_000, metavar="STEPS",
                        help="steps over which epsilon falls from 1.0 to 0.05 (value-based "
                             "variants; default the paper's 100,000)")
    parser.add_argument("--lr", type=float, default=None,
                        help="initial learning rate (default: the variant's)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="training environment override, e.g. terminate_on_collision=true")
    parser.add_argument("--learner-set", action="append", default=[], metavar="NAME=VALUE",
                        help="learner recipe override (a field of the variant's config, e.g. "
                             "rollout_episodes=32 or td_lambda=0.8); VALUE is read as JSON")
    a = parser.parse_args(argv)
    learner = parse_learner_overrides(a.learner_set)
    if a.lr is not None:
        learner["lr"] = a.lr
    return TrainConfig(variant=a.variant, source=a.source, bags=a.bags, steps=a.steps,
                       seed=a.seed, out=a.out, density=a.density, workers=a.workers,
                       ray=a.ray, weights_every=a.weights_every,
                       batch_size=a.batch_size, episodes_per_update=a.episodes_per_update,
                       eval_every_episodes=a.eval_every,
                       eval_episodes=a.eval_episodes, strict=a.strict, resume=a.resume,
                       overwrite=a.overwrite, epsilon_anneal_steps=a.epsilon_anneal_steps,
                       epsilon=a.epsilon, env=parse_overrides(a.set), learner=learner)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-train``: every input is checked (flags, ``--set``, the run folder, the
    resumed checkpoint, the bags) before the run folder is created or touched."""
    from cav_nodes.checkpoint import load_checkpoint
    from training.bags import BagError

    torch.set_num_threads(1)
    try:
        config = parse_args(argv)
        check_out_folder(config)
        episodes: list[Episode] = []
        if config.source == "bags":
            episodes, spec = load_bags(config)
        else:
            spec = sim_spec(config)
        resume = load_checkpoint(Path(config.resume), spec=spec) if config.resume else None
    except BagError as exc:
        print(f"cav-train: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # CheckpointError and SpecError included: the file and the field
        print(f"cav-train: {exc}", file=sys.stderr)
        return 2
    run = Run(config, spec, resume)
    try:
        if config.source == "sim":
            train_sim(run)
        else:
            train_bags(run, episodes)
    finally:
        run.close()
    print(f"[train] done: checkpoints in {run.out / 'checkpoints'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
