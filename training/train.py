"""``cav-train``: learn the agent network and the mixer (or critic), from the in-process scenario
or from bags.

``--source sim``: ``--workers`` collector processes (libsumo runs one simulation per process; Ray
actors with ``--ray [ADDRESS]``) run the scenario with the agent network, epsilon-greedy (epsilon
1.0 -> 0.05 over 100,000 steps), and send back whole episodes while the learner updates: one
update per ``--episodes-per-update`` episodes stored once ``min(batch_size, 8)`` are, with the
collectors' weights refreshed every ``--weights-every`` updates (see :class:`OverlappedLoop`).
PPO's methods collect and then learn (:mod:`training.on_policy`). ``--steps`` is the budget of
environment steps (the paper: 1.5 M). ``--source bags``: every bag under ``--bags`` is decoded
(fallback steps are kept out of the loss) and ``--steps`` worth of updates are made on it; an
unreadable bag is named and skipped, or stops the run with ``--strict``; the run records the
configuration the bags were recorded with.

Seeds (:mod:`cav_core.seeds`): training episode ``k`` of run seed ``S`` runs seed
``training_seed(S, k)``, in the training stream; the greedy evaluations that pick the ``best``
checkpoint (:mod:`training.selection`) and its end-of-run confirmation run the selection stream;
neither meets the held-out report stream. ``metrics.csv`` records each episode's ``seed`` and each
evaluation's ``eval_seeds``.

A run is deterministic: what it collects and learns depends on its configuration only (with
``--collect-ahead`` recorded in it), not on the collectors' timing nor on how many there are, so
Ctrl-C (or any stop) followed by ``--resume RUN`` gives the run an uninterrupted one would have
given (:mod:`training.run`).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from bags.errors import BagError
from cav_core.seeds import SELECTION_FIRST, stream_of, training_seed
from cav_core.spec import CavSpec
from cav_nodes.checkpoint import Checkpoint, load_checkpoint
from msgs_schema.episode import Episode
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig, map_deprecated
from sim_bridge.report import check_writable
from sim_bridge.scenario import generate
from training.collect import (
    CollectorPool,
    CollectorSpec,
    Job,
    Result,
    Weights,
    check_ray_address,
    export_weights,
    init_ray,
    make_pool,
    seed_blocks,
)
from training.config import (
    JOBS_AHEAD,
    RESUMABLE_CHANGES,
    TrainConfig,
    epsilon_at,
    flag_of,
    given_fields,
    tuples_for_lists,
    updates_made,
)
from training.confirm import finish_selection
from training.device import resolve_device
from training.learner import Learner
from training.on_policy import train_on_policy
from training.registry import METHODS, method
from training.run import (
    Run,
    Snapshot,
    StopRequested,
    check_out_folder,
    resumable_state,
    snapshot_state,
    stored_config,
)
from training.state import StateError


def sim_spec(config: TrainConfig) -> CavSpec:
    """The spec of the run's scenario (generates its files, cached)."""
    env = config.env_config
    return spec_for(env, generate(env.scenario, step_length_s=env.step_length_s))


# ---------------------------------------------------------------------- the value methods' loop
@dataclass(frozen=True)
class _Planned:
    """A train job as the loop released it: its index (issue order), seed, weights version and
    exploration are fixed at release, whenever a collector then runs it."""

    index: int
    seed: int
    version: int
    epsilon: float

    def job(self) -> Job:
        return Job("train", self.seed, self.version, epsilon=self.epsilon, tag=self.index)


@dataclass
class _Evaluation:
    """An evaluation under way: its figures arrive in parts, one per collector."""

    tag: int
    episode: int
    env_steps: int
    updates: int
    version: int
    snapshot: Snapshot
    parts: int = 0
    records: list[dict[str, Any]] = field(default_factory=list)


class OverlappedLoop:
    """Collection and learning at once, deterministic.

    The loop's logic runs on a logical clock, the episodes stored in issue order: episode ``k``
    is stored only after ``0 .. k-1`` (a result that arrives early waits in :attr:`arrived`),
    then the learner makes the updates the recipe owes (:func:`~training.config.updates_made`),
    publishing its weights every ``weights_every`` updates, and then the loop releases the train
    jobs the throttle now allows: at most ``collect_ahead`` (:attr:`TrainConfig.collect_ahead`)
    beyond what the updates have consumed, within the budget. A released job's seed, weights version
    and epsilon are fixed then; collectors run released jobs as they have room
    (:data:`JOBS_AHEAD` each). So every episode, update and evaluation is a function of the
    configuration alone: the collectors' speed only changes when things happen, never what.

    An episode comes from a policy at most ``weights_every - 1 + collect_ahead /
    episodes_per_update`` updates behind the learner (2 with the defaults); QMIX learns off
    policy from a replay of 5,000 episodes, so this lag is far smaller than the replay's own.
    Evaluations (greedy, the selection seeds) run in the collectors with a snapshot of the
    networks and are judged in the order they were started; the best checkpoint is that
    snapshot.
    """

    def __init__(self, run: Run, pool: CollectorPool) -> None:
        self.run = run
        self.cfg = run.config
        self.pool = pool
        self.ahead = int(run.config.collect_ahead or JOBS_AHEAD * pool.size)
        self.version = 0
        self.weights: dict[int, Weights] = {0: export_weights(run.learner.agent)}
        self.released: dict[int, _Planned] = {}
        """Released jobs not stored yet, by index."""
        self.next_index = 0
        self.env_steps = 0
        self.arrived: dict[int, Result] = {}
        self.unsubmitted: list[int] = []
        self.collector_version = [-1] * pool.size
        self.train_in_flight = [0] * pool.size
        self.stats: dict[str, float] = {}
        self.evaluations: dict[int, _Evaluation] = {}
        self.next_tag = 0
        self.next_judged = 0
        self.last_evaluated = -1
        self.learn_s = 0.0
        if run.loop_state:
            self._restore(run.loop_state)

    # ------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        """The loop's counters, its released jobs and the weights they need, its evaluations
        under way (re-run on resume: what a collector was doing is lost with it)."""
        versions = {p.version for p in self.released.values()} | {self.version} | {
            e.version for e in self.evaluations.values()}
        return {
            "version": self.version, "next_index": self.next_index, "env_steps": self.env_steps,
            "next_tag": self.next_tag, "next_judged": self.next_judged,
            "last_evaluated": self.last_evaluated, "ahead": self.ahead,
            "stats": dict(self.stats),
            "released": [[p.index, p.seed, p.version, p.epsilon]
                         for p in sorted(self.released.values(), key=lambda p: p.index)],
            "weights": {str(v): self.weights[v] for v in sorted(versions)},
            "evaluations": [
                {"tag": e.tag, "episode": e.episode, "env_steps": e.env_steps,
                 "updates": e.updates, "version": e.version,
                 "snapshot": snapshot_state(e.snapshot)}
                for e in sorted(self.evaluations.values(), key=lambda e: e.tag)],
        }

    def _restore(self, state: dict[str, Any]) -> None:
        self.version = int(state["version"])
        self.next_index = int(state["next_index"])
        self.env_steps = int(state["env_steps"])
        self.next_tag, self.next_judged = int(state["next_tag"]), int(state["next_judged"])
        self.last_evaluated = int(state["last_evaluated"])
        self.ahead = int(state["ahead"])
        self.stats = {k: float(v) for k, v in state["stats"].items()}
        self.weights = {int(v): {k: t.numpy() for k, t in w.items()}
                        for v, w in state["weights"].items()}
        for index, seed, version, epsilon in state["released"]:
            self.released[int(index)] = _Planned(int(index), int(seed), int(version),
                                                 float(epsilon))
            self.unsubmitted.append(int(index))
        for e in state["evaluations"]:
            evaluation = _Evaluation(int(e["tag"]), int(e["episode"]), int(e["env_steps"]),
                                     int(e["updates"]), int(e["version"]),
                                     self.run.snapshot_from(e["snapshot"]))
            self.evaluations[evaluation.tag] = evaluation
            self._submit_evaluation(evaluation)

    def save_state(self) -> None:
        self.run.save_state(self.env_steps, self.state())

    # ------------------------------------------------------------ jobs out
    def _release(self) -> None:
        """Release the train jobs the throttle and the budget allow now (logical time)."""
        run, cfg = self.run, self.cfg
        while True:
            in_flight = self.next_index - run.stored
            if self.env_steps + in_flight * run.episode_steps >= cfg.steps:
                return
            consumed = run.learner.updates * cfg.episodes_per_update
            if self.next_index >= min(cfg.batch_size, 8) + consumed + self.ahead:
                return
            planned = _Planned(self.next_index, training_seed(cfg.seed, self.next_index),
                               self.version, epsilon_at(cfg, self.env_steps))
            self.released[planned.index] = planned
            self.unsubmitted.append(planned.index)
            self.next_index += 1

    def _submit(self, index: int, job: Job) -> None:
        stale = self.collector_version[index] != job.version
        self.pool.submit(index, job, self.weights[job.version] if stale else None)
        self.collector_version[index] = job.version

    def _dispatch(self) -> None:
        """Hand released jobs to collectors with room, in index order."""
        while self.unsubmitted:
            free = [i for i in range(self.pool.size) if self.train_in_flight[i] < JOBS_AHEAD]
            if not free:
                return
            index = min(free, key=lambda i: (self.train_in_flight[i], i))
            planned = self.released[self.unsubmitted.pop(0)]
            self._submit(index, planned.job())
            self.train_in_flight[index] += 1

    def _publish(self) -> None:
        """A new weights version: jobs released from now on run with the learner's weights."""
        self.version += 1
        self.weights[self.version] = export_weights(self.run.learner.agent)
        needed = {p.version for p in self.released.values()} | {
            e.version for e in self.evaluations.values()} | {self.version}
        for version in [v for v in self.weights if v not in needed]:
            del self.weights[version]

    def _start_evaluation(self) -> None:
        """Greedy episodes on the selection seeds with the weights of now, split over the
        collectors; the last checkpoint and the resumable state are written now."""
        self._publish()
        run = self.run
        run.save("last", self.env_steps)
        self.last_evaluated = run.stored
        evaluation = _Evaluation(self.next_tag, run.stored, self.env_steps, run.learner.updates,
                                 self.version, run.snapshot())
        self.next_tag += 1
        self.evaluations[evaluation.tag] = evaluation
        self._submit_evaluation(evaluation)
        self.save_state()

    def _submit_evaluation(self, evaluation: _Evaluation) -> None:
        blocks = seed_blocks(SELECTION_FIRST, self.cfg.eval_episodes, self.pool.size)
        evaluation.parts, evaluation.records = len(blocks), []
        for index, (first, count) in enumerate(blocks):
            self._submit(index, Job("eval", first, evaluation.version, count=count,
                                    tag=evaluation.tag))

    # ------------------------------------------------------------ results in
    def _receive(self, index: int, result: Result) -> None:
        if result.job.kind == "eval":
            evaluation = self.evaluations[result.job.tag]
            evaluation.records += result.records
            evaluation.parts -= 1
            self._judge_ready()
            return
        self.train_in_flight[index] -= 1
        self.arrived[result.job.tag] = result
        while self.run.stored in self.arrived and not self.run.stop.requested:
            self._store(self.arrived.pop(self.run.stored))

    def _store(self, result: Result) -> None:
        """Episode ``run.stored`` in order: store, learn, log, evaluate, release."""
        run, cfg = self.run, self.cfg
        planned = self.released.pop(run.stored)
        episode, summary = result.episode, result.summary
        run.store(episode)
        self.env_steps += episode.length
        self._learn()
        run.log({"episode": run.stored, "env_steps": self.env_steps,
                 "updates": run.learner.updates, "seed": planned.seed,
                 "episode_reward": summary["episode_reward"],
                 "collisions": summary["collisions"], "epsilon": planned.epsilon,
                 "loss": self.stats.get("loss", ""), "learning_rate": self.stats.get("lr", ""),
                 "mean_q": self.stats.get("q_taken_mean", "")})
        if cfg.eval_every_episodes and run.stored % cfg.eval_every_episodes == 0:
            self._start_evaluation()
        self._release()
        if run.stored % 20 == 0:
            run.progress(self.env_steps, cfg.steps, run.stored,
                         f"reward {summary['episode_reward']:.1f}, "
                         f"collisions {summary['collisions']}, {run.learner.updates} updates")
        if run.state_due() and not run.stop.requested:
            self.save_state()

    def _judge_ready(self) -> None:
        """Judge the finished evaluations in the order they were started."""
        while (self.next_judged in self.evaluations
               and self.evaluations[self.next_judged].parts == 0):
            evaluation = self.evaluations.pop(self.next_judged)
            self.next_judged += 1
            records = sorted(evaluation.records, key=lambda r: r["seed"])
            figures = self.run.judge(records, evaluation.env_steps, evaluation.snapshot)
            self.run.log({"episode": evaluation.episode, "env_steps": evaluation.env_steps,
                          "updates": evaluation.updates, **figures})

    def _learn(self) -> None:
        """The updates the recipe owes for the episodes stored."""
        run, cfg = self.run, self.cfg
        learner = run.learner
        assert isinstance(learner, Learner)  # the value-based methods' loop
        while learner.updates < updates_made(cfg, run.stored):
            start = time.perf_counter()
            self.stats = learner.update(run.replay.sample(cfg.batch_size))
            self.learn_s += time.perf_counter() - start
            if learner.updates % cfg.weights_every == 0:
                self._publish()

    # ------------------------------------------------------------ the loop
    def run_all(self) -> bool:
        """Until the budget is collected, learned from and evaluated; ``False`` if a stop was
        asked for (the resumable state is then saved)."""
        run = self.run
        if self.cfg.init_from and run.stored == 0 and self.next_tag == 0:
            self._start_evaluation()  # the rule's clone is the first candidate for best
        self._release()
        while run.stored < self.next_index:
            if run.stop.requested:
                self.save_state()
                return False
            self._dispatch()
            for index, result in self.pool.poll(0.05):
                self._receive(index, result)
        if self.last_evaluated != run.stored:
            self._start_evaluation()  # the final one
        while self.evaluations:
            if run.stop.requested:
                self.save_state()
                return False
            for index, result in self.pool.poll(0.05):
                self._receive(index, result)
        return True


def train_sim(run: Run) -> bool:
    """Train from the in-process scenario with ``--workers`` collectors (local processes, or Ray
    actors with ``--ray``): the value methods in the :class:`OverlappedLoop`, PPO's on policy.
    ``False`` when stopped before the budget (a resumable state is saved)."""
    cfg = run.config
    if run.method.family.on_policy:
        return train_on_policy(run)
    pool = make_pool(cfg.workers, CollectorSpec(cfg.density, dict(cfg.env),
                                                run.learner.agent.config.as_dict()), cfg.ray)
    loop = OverlappedLoop(run, pool)
    try:
        finished = loop.run_all()
    finally:
        pool.close()
    if not finished:
        return False
    run.save("last", loop.env_steps)
    loop.save_state()
    run.record_schedule()
    elapsed = time.monotonic() - run.started
    done = loop.env_steps - int(run.loop_state.get("env_steps_at_start", 0))
    print(f"[train] {loop.env_steps:,} steps, {run.stored} episodes, "
          f"{run.learner.updates} updates; this process: {elapsed:.1f} s, "
          f"{done / max(elapsed, 1e-9):,.0f} steps/s end to end, learner busy "
          f"{100 * loop.learn_s / max(elapsed, 1e-9):.0f} %", file=sys.stderr, flush=True)
    return True


# ---------------------------------------------------------------------- bags
def load_bags(config: TrainConfig) -> tuple[list[Episode], CavSpec, EnvConfig]:
    """Every readable episode under ``--bags``, the one spec they were recorded with, and the
    configuration they were recorded with (a bag without one is decoded with the command line's,
    with a warning). Episodes on the selection or report seeds are refused: training on them
    would spoil the checkpoint choice or the held-out figures."""
    from bags.decode import read_bags  # here: rosbags is needed for bags only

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
    recorded = [c.run.flat_config() for c in contents if c.run is not None]
    env_config = config.env_config
    if recorded:
        env_config = EnvConfig.from_recorded(tuples_for_lists(recorded[0]))
        for flat in recorded[1:]:
            different = sorted(k for k in set(flat) | set(recorded[0])
                               if flat.get(k) != recorded[0].get(k))
            if different:
                raise BagError(f"the bags under {config.bags} were recorded with different "
                               f"configurations ({', '.join(different)})")
    episodes = [ep for c in contents for ep in c.episodes]
    _refuse_held_out_seeds(episodes, f"a bag under {config.bags}", "training data")
    return episodes, spec, env_config


def _refuse_held_out_seeds(episodes: list[Episode], where: str, what: str) -> None:
    """:class:`BagError` for the first episode on the selection or report seeds: training on
    them would spoil the checkpoint choice or the held-out figures."""
    for ep in episodes:
        stream = stream_of(ep.seed)
        if stream in ("selection", "report"):
            raise BagError(f"{where} holds episode seed {ep.seed}, on the {stream} seeds: "
                           f"record {what} on the development or training seeds "
                           f"(cav_core.seeds)")


DEMONSTRATION_REWARD_FIELDS = ("reward", "alpha_low_speed", "alpha_speed", "alpha_collision",
                               "v_min_mps")
"""What demonstrations must have been recorded with as the run has it: the reward."""


def load_demonstrations(config: TrainConfig, spec: CavSpec) -> list[Episode]:
    """``--init-bags``: every readable episode under the folder, checked to observe what the
    run observes (the same observation layout, junction map, slots and action table; the road
    side they were recorded under may differ) and to hold no selection or report seed."""
    from bags.decode import read_bags  # here: rosbags is needed for bags only

    folder = config.init_bags
    contents = [c for c in read_bags(Path(folder), strict=config.strict) if c.episodes]
    if not contents:
        raise BagError(f"--init-bags {folder}: no readable episode")
    for c in contents:
        different = spec.differences(c.spec, ignore=("road_side", "stop_margin_m"))
        if different:
            raise BagError(f"--init-bags {folder}: a bag was recorded with another observation "
                           f"than the run's ({'; '.join(d.split(':')[0] for d in different)})")
    mine = config.env_config.as_dict()
    for c in contents:  # the recorded rewards are what the fit's TD loss learns the values of
        theirs = EnvConfig.from_recorded(tuples_for_lists(c.run.flat_config())).as_dict() if (
            c.run is not None) else mine
        different = [k for k in DEMONSTRATION_REWARD_FIELDS if theirs.get(k) != mine.get(k)]
        if different:
            raise BagError(f"--init-bags {folder}: a bag was recorded with another reward than "
                           f"the run's ({', '.join(f'{k}={theirs.get(k)!r}' for k in different)}"
                           f"; record with the run's --set values)")
    episodes = [ep for c in contents for ep in c.episodes]
    _refuse_held_out_seeds(episodes, f"--init-bags {folder}", "demonstrations")
    return episodes


def train_bags(run: Run, episodes: list[Episode]) -> bool:
    """Updates on recorded episodes (fallback steps are kept out of the loss): ``--steps`` worth
    of data, one update per episode length. ``False`` when stopped before the budget."""
    cfg = run.config
    held = run.loop_state.get("bags")
    if held is not None and int(held) != len(episodes):
        raise StateError(f"the bags under {cfg.bags} hold {len(episodes)} episodes; the run "
                         f"being resumed was trained on {held}")
    for ep in episodes:
        run.replay.add(ep)
    data_steps = sum(ep.length for ep in episodes)
    print(f"[train] {len(episodes)} episodes ({data_steps} steps, "
          f"{int(sum(ep.fallback.sum() for ep in episodes))} fallback slot-steps) from {cfg.bags}",
          file=sys.stderr)
    updates = max(1, cfg.steps // run.episode_steps)
    learner = run.learner
    assert isinstance(learner, Learner)  # PPO methods are refused for bags by TrainConfig

    def save_state() -> None:
        run.save_state(learner.updates * run.episode_steps, {"bags": len(episodes)},
                       replay_chunks=False)

    while learner.updates < updates:
        if run.stop.requested:
            save_state()
            return False
        stats = learner.update(run.replay.sample(cfg.batch_size))
        k = learner.updates
        run.log({"episode": k, "env_steps": k * run.episode_steps, "updates": k,
                 "loss": stats["loss"], "learning_rate": stats["lr"],
                 "mean_q": stats["q_taken_mean"]})
        if run.state_due():
            save_state()
    run.save("last", data_steps)
    run.save("best", data_steps)
    save_state()
    run.record_schedule()
    return True


# ---------------------------------------------------------------------- entry points
def _resume_config(given: dict[str, Any]) -> TrainConfig:
    """The configuration of a resumed run: the one its folder records, with only
    :data:`RESUMABLE_CHANGES` taken from ``given``; a contradicting flag is an error."""
    run_dir, _ = resumable_state(Path(given["resume"]))
    stored = stored_config(run_dir)
    stored["learner"] = tuples_for_lists(stored.get("learner", {}))
    stored["env"] = tuples_for_lists(stored.get("env", {}))
    conflicts = []
    for name, value in given.items():
        if name in RESUMABLE_CHANGES:
            continue
        if name == "out":
            if Path(value).resolve() != run_dir.resolve():
                conflicts.append(f"--out {value} (the run is {run_dir})")
            continue
        if name == "overwrite" and value:
            conflicts.append("--overwrite (a resumed run continues its folder)")
            continue
        if name == "env":  # in this version's names (stored_config maps the run's own)
            theirs = {"warmup_driver": "policy", **stored["env"]}
            mine = {"warmup_driver": theirs["warmup_driver"], **map_deprecated(value)}
            if mine != theirs:
                conflicts.append(f"--set {mine!r} (the run has {theirs!r})")
            continue
        if stored.get(name) != value:
            conflicts.append(f"{flag_of(name)} {value!r} (the run has {stored.get(name)!r})")
    if conflicts:
        raise ValueError(f"--resume {given['resume']} continues a {stored['variant']} run with "
                         f"its own configuration; these flags contradict it: "
                         f"{'; '.join(conflicts)}. Drop them to continue it as it was")
    stored.update({k: given[k] for k in RESUMABLE_CHANGES if k in given})
    stored.update(out=str(run_dir), resume=str(run_dir), overwrite=False, warm_start="")
    return TrainConfig(**stored)


def check_warm_start(config: TrainConfig, spec: CavSpec) -> Checkpoint:
    """The checkpoint ``--warm-start`` names, checked against the scenario and the method: its
    mixer or critic must be the kind this method builds."""
    checkpoint = load_checkpoint(Path(config.warm_start), spec=spec)
    theirs = str(checkpoint.meta.get("variant", ""))
    ours = method(config.variant)
    if checkpoint.mixer_state and theirs != config.variant:
        other = METHODS.get(theirs)
        same_kind = other is not None and other.family is ours.family and all(
            other.config().as_dict().get(k) == ours.config().as_dict().get(k)
            for k in ("mixer", "critic", "mixer_embed_dim", "critic_hidden", "critic_layers"))
        if not same_kind:
            theirs_part = "critic" if other is not None and other.family.on_policy else "mixer"
            ours_part = "critic" if ours.family.on_policy else "mixer"
            raise ValueError(f"--warm-start {config.warm_start} is a {theirs} checkpoint: its "
                             f"{theirs_part} does not fit the {ours_part} of a {config.variant} "
                             "run (warm-start from a checkpoint of the same kind)")
    return checkpoint


def _connect_ray(config: TrainConfig) -> bool:
    """Join the cluster ``--ray`` names, or start the local instance (``--ray`` alone), unless
    this process is connected already; ``True`` when it connected here (the caller then shuts
    Ray down). ``ValueError`` naming the address when no cluster answers within
    :data:`training.collect.RAY_CONNECT_TIMEOUT_S`."""
    import ray  # only with --ray: importing Ray costs a second

    if ray.is_initialized():
        return False
    assert config.ray is not None
    init_ray(config.ray, config.workers)
    return True


def train(config: TrainConfig, stop: StopRequested | None = None) -> int:
    """Run the training ``config`` describes; the exit code of ``cav-train`` (0 done, 1 data
    error, 2 bad input, 130 stopped with a resumable state). Every input is checked (the run
    folder, the resumed state, the warm start, the bags, the Ray address) before the run folder
    is created or touched: the run folder's place (:func:`check_writable`), the device, and,
    last, the Ray cluster, which must answer (:func:`init_ray`, bounded) before anything is
    written."""
    torch.set_num_threads(1)
    owns_ray = False
    try:
        check_writable(Path(config.out), "--out", folder=True)
        check_out_folder(config)
        resolve_device(config.device)
        if config.ray is not None:
            check_ray_address(config.ray)
        state = None
        if config.resume:
            _, state = resumable_state(Path(config.resume))
        episodes: list[Episode] = []
        if config.source == "bags":
            episodes, spec, env_config = load_bags(config)
        else:
            spec, env_config = sim_spec(config), config.env_config
        warm = check_warm_start(config, spec) if config.warm_start else None
        demos = (load_demonstrations(config, spec)
                 if config.init_bags and state is None else None)
        if config.ray is not None and config.source == "sim":
            owns_ray = _connect_ray(config)  # the last check: it starts or joins a cluster
    except BagError as exc:
        print(f"cav-train: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # CheckpointError, SpecError, StateError: the file and the field
        print(f"cav-train: {exc}", file=sys.stderr)
        return 2
    try:
        with stop or StopRequested() as stopper:
            run = Run(config, spec, env_config, state=state, warm=warm, stop=stopper,
                      demonstrations=demos)
            try:
                finished = (train_sim(run) if config.source == "sim"
                            else train_bags(run, episodes))
            finally:
                run.close()
    finally:
        if owns_ray:
            import ray  # only with --ray (see _connect_ray)

            ray.shutdown()
    if not finished:
        print(f"[train] stopped: resume with cav-train --resume {run.out}", file=sys.stderr)
        return 130
    if (run.out / "selection.json").is_file():
        best = finish_selection(run.out, config.confirm_episodes)
        print(f"[train] best: evaluation {best}", file=sys.stderr)
    print(f"[train] done: checkpoints in {run.out / 'checkpoints'}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-train`` (flags: ``cav-train --help``, generated from
    :class:`~training.config.TrainConfig`)."""
    try:
        given = given_fields(argv)
        config = _resume_config(given) if given.get("resume") else TrainConfig(**given)
    except ValueError as exc:
        print(f"cav-train: {exc}", file=sys.stderr)
        return 2
    return train(config)


if __name__ == "__main__":
    raise SystemExit(main())
