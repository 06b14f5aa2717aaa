"""The on-policy training loop of the PPO variants (``mappo``, ``ippo``): collect, then learn.

Each round publishes the actor's weights, has the collectors (local processes or Ray actors, the
same pools as QMIX's loop) run ``rollout_episodes`` episodes whose actions are drawn from the
actor's masked softmax, and then makes the PPO update on exactly those episodes
(:meth:`training.ppo.PPOLearner.update`). Unlike QMIX's overlapped loop, the collectors wait while
the learner updates: PPO's ratio needs the rollout to come from the weights being updated, and
the update is a small share of a round (4 epochs over 16 episodes against 3,200 environment
steps). The episodes of a round are ordered by seed before the update, so a run does not depend
on which collector finished first.

Evaluations (greedy, the selection seeds of :mod:`cav_core.seeds`, split over the collectors)
run every ``--eval-every`` episodes, at a round's end, and at the end of the run; the best
checkpoint follows the trainer's rule (:mod:`training.selection`). ``metrics.csv``
has one row per episode with its seed and PPO's own quantities: the round's ``loss`` (PPO's
total), ``value_mean`` (the critic's mean value estimate, in returns' units), ``entropy`` and
``approx_kl``; TensorBoard also gets ``losses/policy``, ``losses/value`` and
``charts/clip_fraction``. Training episode ``k`` runs seed ``training_seed(run seed, k)``.

The resumable state is saved at the end of every round (a stop asked for mid-round takes effect
there), so ``--resume`` continues the run exactly.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from cav_core.seeds import SELECTION_FIRST, training_seed
from training.collect import (
    CollectorPool,
    CollectorSpec,
    Job,
    Result,
    export_weights,
    make_pool,
    seed_blocks,
)
from training.ppo import PPOLearner
from training.run import Run


class _Collectors:
    """A pool plus which weights version each collector holds (weights travel only when older)."""

    def __init__(self, pool: CollectorPool) -> None:
        self.pool = pool
        self.held = [-1] * pool.size

    def run(self, jobs: list[Job], weights: dict[str, np.ndarray]) -> list[Result]:
        """Run ``jobs`` (all of one weights version) round-robin over the collectors; wait for
        every result."""
        for k, job in enumerate(jobs):
            index = k % self.pool.size
            self.pool.submit(index, job, weights if self.held[index] != job.version else None)
            self.held[index] = job.version
        results: list[Result] = []
        while len(results) < len(jobs):
            results += [result for _, result in self.pool.poll(0.05)]
        return results


def _evaluate(run: Run, collectors: _Collectors, version: int, weights: dict[str, np.ndarray],
              episode: int, env_steps: int) -> None:
    """Greedy episodes on the selection seeds with the weights of now; logs and judges them."""
    cfg = run.config
    run.save("last", env_steps)
    snapshot = run.snapshot()
    jobs = [Job("eval", first, version, count=count)
            for first, count in seed_blocks(SELECTION_FIRST, cfg.eval_episodes,
                                            collectors.pool.size)]
    records = sorted((r for result in collectors.run(jobs, weights) for r in result.records),
                     key=lambda r: r["seed"])
    figures = run.judge(records, env_steps, snapshot)
    run.log({"episode": episode, "env_steps": env_steps, "updates": run.learner.updates,
             **figures})


def train_on_policy(run: Run) -> bool:
    """Train a PPO method from the in-process scenario (see the module docstring); ``False``
    when stopped before the budget (a resumable state is saved)."""
    cfg = run.config
    learner = run.learner
    assert isinstance(learner, PPOLearner)
    pcfg = learner.config
    spec = CollectorSpec(cfg.density, dict(cfg.env), learner.agent.config.as_dict(),
                         sample_actions=True)
    loop = run.loop_state
    episodes, env_steps = int(loop.get("episodes", 0)), int(loop.get("env_steps", 0))
    version, last_evaluated = int(loop.get("version", 0)), int(loop.get("last_evaluated", -1))

    def save_state() -> None:
        run.save_state(env_steps, {"episodes": episodes, "env_steps": env_steps,
                                   "version": version, "last_evaluated": last_evaluated},
                       replay_chunks=False)

    collectors = _Collectors(make_pool(cfg.workers, spec, cfg.ray))
    try:
        while env_steps < cfg.steps:
            if run.stop.requested:
                save_state()
                return False
            version += 1
            weights = export_weights(learner.agent)
            left = math.ceil((cfg.steps - env_steps) / run.episode_steps)
            jobs = [Job("train", training_seed(cfg.seed, episodes + k), version, tag=episodes + k)
                    for k in range(min(pcfg.rollout_episodes, left))]
            results = sorted(collectors.run(jobs, weights), key=lambda r: r.job.tag)
            stats = learner.update([r.episode for r in results])
            for key, tag in (("policy_loss", "losses/policy"), ("value_loss", "losses/value"),
                             ("clip_fraction", "charts/clip_fraction")):
                run.tb.add_scalar(tag, stats[key], env_steps)
            due = False
            for result in results:
                episodes += 1
                env_steps += result.episode.length
                run.log({"episode": episodes, "env_steps": env_steps,
                         "updates": learner.updates, "seed": result.job.seed,
                         "episode_reward": result.summary["episode_reward"],
                         "collisions": result.summary["collisions"],
                         "loss": stats["loss"], "learning_rate": stats["lr"],
                         "value_mean": stats["value_mean"], "entropy": stats["entropy"],
                         "approx_kl": stats["approx_kl"]})
                due = due or bool(cfg.eval_every_episodes
                                  and episodes % cfg.eval_every_episodes == 0)
            rewards = [r.summary["episode_reward"] for r in results]
            run.progress(env_steps, cfg.steps, episodes,
                         f"reward {np.mean(rewards):.1f}, entropy {stats['entropy']:.3f}, "
                         f"kl {stats['approx_kl']:.4f}, {learner.updates} updates")
            if due:
                version += 1
                _evaluate(run, collectors, version, export_weights(learner.agent), episodes,
                          env_steps)
                last_evaluated = episodes
            save_state()
        if last_evaluated != episodes:
            version += 1
            _evaluate(run, collectors, version, export_weights(learner.agent), episodes,
                      env_steps)
            last_evaluated = episodes
    finally:
        collectors.pool.close()
    run.save("last", env_steps)
    save_state()
    elapsed = time.monotonic() - run.started
    print(f"[train] {env_steps:,} steps, {episodes} episodes, {learner.rollouts} rollouts, "
          f"{learner.updates} updates; this process: {elapsed:.1f} s", file=sys.stderr,
          flush=True)
    return True
