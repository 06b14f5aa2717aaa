"""``cav-bench train``: a real ``cav-train`` run of a short budget, timed end to end, and the
1.5 M-step budget projected from its measured rate; ``cav-bench collect``: collection throughput
with 1, 2, ... collectors (local processes or Ray actors) and what the learner's rate means for
the largest useful cluster.

``train`` first times the learner on one batch of 64 real episodes of 200 steps (the fused
recurrence against the ``GRUCell`` loop it replaced, same batch, same process, interleaved),
then runs ``cav-train --steps STEPS`` in a subprocess with its evaluations (every 200 episodes,
10 episodes, and the final one), exactly as a user would. From the run's ``metrics.csv``
(``wall_s`` per row) it takes the rate of the run's second half, which excludes the start-up
(process spawn, imports, SUMO start) and the first, fully random episodes, and projects
``budget`` steps as the measured run's wall time plus the remaining steps at that rate. The last
line reads ``projected_minutes=<float>``; the first names the device the learner ran on
(``--device``, as ``cav-train``'s). ``--time-limit SECONDS`` stops the measured run there the way
Ctrl-C stops a run (a resumable state) and projects from where it got: how ``scripts/gpu-check.sh``
measures a machine in a fixed time. ``--train-args`` passes more ``cav-train`` flags (another
recipe). Raw libsumo is timed on the run's own scenario just before and just after the run, and
``train_ratio=`` is the run's second-half rate over it: a ratio, comparable between machines
whose absolute speeds differ.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from bench.env import raw_episode_s
from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_nodes.agent_net import untrained_network
from cav_nodes.policies import NetworkTeam
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from training.collect import CollectorSpec, Job, export_weights, make_pool
from training.config import TrainConfig, parse_args
from training.device import device_name, resolve_device
from training.learner import time_updates
from training.replay import collate
from training.rollout import collect_episode


def learner_rates(episodes: int = 4, batch_size: int | None = None, updates: int = 3,
                  device: torch.device | str = "cpu") -> dict[str, float]:
    """Updates/s of the learner's fused recurrence and of the ``GRUCell`` loop on one batch of
    ``batch_size`` real episodes (default: the trainer's default batch; 1 thread), the learner
    on ``device``."""
    batch_size = batch_size if batch_size is not None else TrainConfig().batch_size
    torch.set_num_threads(1)
    env = IntersectionEnv(EnvConfig())
    try:
        team = NetworkTeam(untrained_network(0), 8, epsilon=0.3)
        collected = [collect_episode(env, team, k) for k in range(episodes)]
    finally:
        env.close()
    batch = collate([collected[i % len(collected)] for i in range(batch_size)])
    return time_updates(batch, updates, device=device)


def raw_libsumo_rate(config: EnvConfig, episodes: int = 3, seed: int = 0) -> float:
    """Steps/s of bare ``libsumo.simulationStep`` on the scenario files of ``config`` (the
    baseline of ``train_ratio``; SUMO drives every vehicle, nothing is read)."""
    env = IntersectionEnv(config)  # generates the scenario files and starts libsumo once
    try:
        spent = sum(raw_episode_s(env, seed + episode) for episode in range(episodes))
        steps = episodes * env.episode_limit
    finally:
        env.close()
    return steps / spent


def _train_rows(metrics: Path) -> list[tuple[float, float]]:
    """``(wall_s, env_steps)`` of the training rows of a run's ``metrics.csv``."""
    rows = []
    with metrics.open(newline="") as f:
        for row in csv.DictReader(f):
            if row.get("episode_reward", "") != "" and row.get("wall_s", "") != "":
                rows.append((float(row["wall_s"]), float(row["env_steps"])))
    return rows


def timed_run(steps: int, workers: int, out: Path, ray: str | None = None,
              extra: tuple[str, ...] = (), time_limit_s: float | None = None
              ) -> dict[str, float]:
    """Run ``cav-train --steps steps`` in a subprocess; wall time, end-to-end and second-half
    rates (steps/s), and ``stopped`` (1.0 if ``time_limit_s`` ran out first: the run was then
    stopped as Ctrl-C stops it, with a resumable state, and measured as far as it got)."""
    argv = [sys.executable, "-m", "training.train", "--steps", str(steps), "--workers",
            str(workers), "--out", str(out), "--overwrite", *extra]
    if ray is not None:
        argv += ["--ray", *([ray] if ray else [])]
    start = time.perf_counter()
    proc = subprocess.Popen(argv)
    stopped = False
    try:
        proc.wait(timeout=time_limit_s)
    except subprocess.TimeoutExpired:
        stopped = True
        proc.send_signal(signal.SIGINT)  # the trainer saves its state and exits with 130
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wall_s = time.perf_counter() - start
    if proc.returncode != (130 if stopped else 0):
        raise subprocess.CalledProcessError(proc.returncode, argv)
    rows = _train_rows(out / "metrics.csv")
    total_steps = rows[-1][1]
    mid = next(r for r in rows if r[1] >= total_steps / 2)
    late_rate = (rows[-1][1] - mid[1]) / max(rows[-1][0] - mid[0], 1e-9)
    return {"wall_s": wall_s, "steps": total_steps, "rate": total_steps / wall_s,
            "late_rate": late_rate, "stopped": float(stopped)}


def main_train(steps: int = 100_000, budget: int = 1_500_000, workers: int = 2,
               ray: str | None = None, keep: Path | None = None, device: str = "auto",
               extra: tuple[str, ...] = (), time_limit_s: float | None = None) -> float:
    """Print the device, the learner's rates, the measured run and the projection; return the
    projection. ``device`` is ``cav-train --device``; ``extra`` more ``cav-train`` flags;
    ``time_limit_s`` stops the measured run there if it has not finished (the projection then
    starts from where it got)."""
    where_learner = resolve_device(device)
    print(f"device: {device_name(where_learner)} (--device {device}); collectors on the CPU, "
          f"{os.cpu_count()} cores", flush=True)
    rates = learner_rates(device=where_learner)
    print(f"learner (qmix, batch {TrainConfig().batch_size} x 200 steps, 1 thread, same batch, "
          f"interleaved): fused "
          f"{rates['fused_updates_per_s']:.2f} updates/s, GRUCell loop "
          f"{rates['reference_updates_per_s']:.2f} updates/s (x{rates['speedup']:.2f})",
          flush=True)
    # The baseline of train_ratio: raw libsumo on the run's own scenario, before and after the
    # run (their mean), so that a machine whose speed drifts during the run weighs on both.
    scenario = parse_args(["--steps", str(steps), *extra]).env_config
    raw_before = raw_libsumo_rate(scenario)
    with tempfile.TemporaryDirectory() as tmp:
        out = keep if keep is not None else Path(tmp) / "run"
        run = timed_run(steps, workers, out, ray, extra=("--device", device, *extra),
                        time_limit_s=time_limit_s)
    raw = 0.5 * (raw_before + raw_libsumo_rate(scenario))
    remaining = max(0.0, budget - run["steps"])
    projected_s = run["wall_s"] + remaining / run["late_rate"]
    where = "local processes" if ray is None else f"Ray actors ({ray or 'local Ray'})"
    flags = " ".join(extra)
    print(f"cav-train --steps {steps:,} {flags + ' ' if flags else ''}with its evaluations, "
          f"{workers} collectors as {where}, learner on {device_name(where_learner)}: "
          f"{run['wall_s']:.1f} s wall, {run['rate']:,.0f} steps/s end to end, "
          f"{run['late_rate']:,.0f} steps/s over its second half"
          + (f" (stopped at the {time_limit_s:.0f} s limit after {run['steps']:,.0f} steps)"
             if run["stopped"] else ""))
    print(f"raw libsumo on the run's scenario (before and after the run): {raw:,.0f} steps/s; "
          f"train_ratio={run['late_rate'] / raw:.3f} (the run's second half over raw libsumo)")
    print(f"budget {budget:,} steps: {run['wall_s']:.0f} s measured + "
          f"{remaining:,.0f} steps at {run['late_rate']:,.0f} steps/s")
    print(f"projected_minutes={projected_s / 60:.1f}")
    return projected_s / 60


def collection_rate(workers: int, episodes_each: int, ray: str | None) -> float:
    """Env steps/s of ``workers`` collectors running ``episodes_each`` epsilon-greedy episodes
    each, timed from the first job out to the last episode in (pool start-up excluded)."""
    spec = CollectorSpec(DEFAULT_DENSITY_VEH_H_LANE, {}, untrained_network(0).config.as_dict())
    pool = make_pool(workers, spec, ray)
    weights = export_weights(untrained_network(0))
    try:
        for index in range(workers):  # warm-up: every collector starts its SUMO
            pool.submit(index, Job("train", 10_000 + index, 0, epsilon=0.3), weights)
        done = 0
        while done < workers:
            done += len(pool.poll(1.0))
        start, steps = time.perf_counter(), 0
        for index in range(workers):
            for k in range(episodes_each):
                pool.submit(index, Job("train", index * 1000 + k, 0, epsilon=0.3), None)
        done = 0
        while done < workers * episodes_each:
            for _, result in pool.poll(1.0):
                done += 1
                steps += result.episode.length
        return steps / (time.perf_counter() - start)
    finally:
        pool.close()


def main_collect(workers: list[int], episodes_each: int = 6, ray: str | None = None) -> float:
    """Print collection steps/s for each collector count, the scaling against one collector and
    how many collectors the learner can feed from; the last line is ``ratio=<float>`` (the rate
    of the largest count over one collector's)."""
    rates = {n: collection_rate(n, episodes_each, ray) for n in workers}
    where = "local processes" if ray is None else f"Ray actors ({ray or 'local Ray'})"
    base = rates[workers[0]] / workers[0]
    for n, rate in rates.items():
        print(f"{n} collector(s) as {where}: {rate:,.0f} env steps/s "
              f"(x{rate / base:.2f} one collector's)")
    update_rate = learner_rates(updates=2)["fused_updates_per_s"]
    per_update = TrainConfig().episodes_per_update
    absorbed = update_rate * per_update * 200  # the recipe: one update per K episodes of 200
    print(f"learner: {update_rate:.2f} updates/s absorbs {absorbed:,.0f} env steps/s at the "
          f"recipe's {per_update} episodes per update: about {absorbed / base:.1f} collectors' "
          "worth; more collectors than that wait for the learner")
    ratio = rates[workers[-1]] / rates[workers[0]]
    print(f"ratio={ratio:.2f}")
    return ratio
