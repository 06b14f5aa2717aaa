"""``cav-bench ros``: the lockstep stack against a raw rclpy echo baseline, in the same run.

- baseline: ``bench.echo``: one publisher and 8 echo processes exchanging, per round,
  the stack's per-state message set (clock, step status, odometry + range per slot, one command
  back per slot), nothing else, on rclpy's default executor; and the same echo on the
  ``EventsExecutor`` the stack's nodes spin (a second figure: the stack against raw rclpy on its
  own executor);
- stack: ``cav-launch`` in lockstep with the ``accelerate`` policy (traffic flows: the time-0
  vehicles start at rest, which ``keep`` would leave standing) and 8 CAV processes (no recorder);
  its bridge times every step (commands in, SUMO step, publishing) and every decision round trip
  (state published -> all commands in);
- the recorder: the same stack recording a bag, with the viewer topics (the recorder's default:
  the bridge then builds the road, every vehicle's marker, the slots' poses and the metrics
  each step) and with ``--no-markers`` (contract topics only), each against the same baseline,
  and markers on against off;
- real time: ``cav-launch --mode realtime`` for ``--realtime-steps`` steps at 10 Hz, counting
  deadline misses (a step whose work overran its 100 ms period) and fallback steps.

The baselines and the stacks alternate ``--repeats`` times so machine noise hits them alike; the
figures are medians over repeats. The last line reads ``ratio=<float>`` (stack steps/s over
baseline rounds/s, no recorder).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from msgs_schema.topics import N_SLOTS

ECHO_MODULE = "bench.echo"


def _env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def run_echo(
    rounds: int, domain: int, workdir: Path, executor: str = "default"
) -> dict[str, float]:
    """One baseline run on ``executor`` (``default`` or ``events``); rounds/s and round-trip
    percentiles."""
    out = workdir / f"echo_{domain}.json"
    env = _env(domain)
    echoes = [
        subprocess.Popen([sys.executable, "-m", ECHO_MODULE, "echo", "--slot", str(i),
                          "--executor", executor], env=env)
        for i in range(N_SLOTS)
    ]
    try:
        subprocess.run(
            [sys.executable, "-m", ECHO_MODULE, "publisher", "--rounds", str(rounds),
             "--out", str(out), "--executor", executor],
            env=env, check=True, timeout=600,
        )
    finally:
        for proc in echoes:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    data = json.loads(out.read_text())
    return {"per_s": data["rounds"] / data["elapsed_s"], **_percentiles(data["latencies_s"])}


def run_stack(
    episodes: int, domain: int, workdir: Path, mode: str = "lockstep", extra: tuple = ()
) -> dict[str, float]:
    """One ``cav-launch`` run; steps/s, round-trip percentiles, deadline misses, fallbacks."""
    run_dir = workdir / f"stack_{mode}_{domain}"
    subprocess.run(
        [sys.executable, "-m", "stack.launch", "--episodes", str(episodes), "--seed", "0",
         "--policy", "accelerate", "--mode", mode, "--run-dir", str(run_dir),
         "--domain-id", str(domain), *extra],
        env=_env(domain), check=True, timeout=1800, stdout=subprocess.DEVNULL,
    )
    results = json.loads((run_dir / "bridge_results.json").read_text())
    return {
        "per_s": results["steps"] / sum(results["step_wall_s"]),
        **_percentiles(results["round_trip_s"]),
        "deadline_misses": results["deadline_misses"],
        "fallback_steps": results["fallback_steps"],
        "steps": results["steps"],
    }


def _percentiles(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    return {
        "p50_ms": ordered[len(ordered) // 2] * 1e3,
        "p99_ms": ordered[min(len(ordered) - 1, int(len(ordered) * 0.99))] * 1e3,
    }


def main_ros(repeats: int = 3, episodes: int = 2, realtime_steps: int = 2000) -> float:
    base_domain = 150 + os.getpid() % 40
    with tempfile.TemporaryDirectory(prefix="cav-bench-ros-") as tmp:
        workdir = Path(tmp)
        echo, events_echo, stack, lean, markers = [], [], [], [], []
        for k in range(repeats):
            domain = base_domain + 5 * k
            echo.append(run_echo(episodes * 200, domain, workdir))
            stack.append(run_stack(episodes, domain + 1, workdir))
            events_echo.append(run_echo(episodes * 200, domain + 4, workdir, "events"))
            lean.append(run_stack(episodes, domain + 2, workdir, extra=(
                "--record", str(workdir / f"bag_lean_{k}"), "--no-markers")))
            markers.append(run_stack(episodes, domain + 3, workdir, extra=(
                "--record", str(workdir / f"bag_markers_{k}"))))
            print(f"repeat {k + 1}/{repeats}: baseline {echo[-1]['per_s']:.1f} rounds/s "
                  f"({events_echo[-1]['per_s']:.1f} on the EventsExecutor), "
                  f"stack {stack[-1]['per_s']:.1f} steps/s, recording without markers "
                  f"{lean[-1]['per_s']:.1f}, with markers {markers[-1]['per_s']:.1f}", flush=True)
        realtime = None
        if realtime_steps > 0:
            steps = max(1, realtime_steps)
            realtime = run_stack(1, base_domain + 5 * repeats, workdir, "realtime",
                                 ("--set", f"episode_steps={steps}"))

    def median(runs: list[dict[str, float]], key: str) -> float:
        return statistics.median(r[key] for r in runs)

    ratio = median(stack, "per_s") / median(echo, "per_s")
    print(f"raw rclpy echo (1 publisher, 8 echo processes): {median(echo, 'per_s'):.1f} rounds/s,"
          f" round trip p50 {median(echo, 'p50_ms'):.2f} ms, p99 {median(echo, 'p99_ms'):.2f} ms")
    print(f"raw rclpy echo on the EventsExecutor: {median(events_echo, 'per_s'):.1f} rounds/s, "
          f"round trip p50 {median(events_echo, 'p50_ms'):.2f} ms; the stack against it: "
          f"{median(stack, 'per_s') / median(events_echo, 'per_s'):.3f}")
    print(f"lockstep stack (bridge + 8 CAV processes): {median(stack, 'per_s'):.1f} steps/s, "
          f"decision round trip p50 {median(stack, 'p50_ms'):.2f} ms, "
          f"p99 {median(stack, 'p99_ms'):.2f} ms, "
          f"fallback steps {median(stack, 'fallback_steps'):.0f}")
    base = median(echo, "per_s")
    for name, runs in (("recording, markers off (--no-markers)", lean),
                       ("recording, markers on (the default)", markers)):
        print(f"{name}: {median(runs, 'per_s'):.1f} steps/s, ratio against the baseline "
              f"{median(runs, 'per_s') / base:.3f}, decision round trip p50 "
              f"{median(runs, 'p50_ms'):.2f} ms, p99 {median(runs, 'p99_ms'):.2f} ms")
    print(f"recorder throughput, markers on / off: "
          f"{median(markers, 'per_s') / median(lean, 'per_s'):.3f}")
    if realtime is not None:
        print(f"real time at 10 Hz: {realtime['deadline_misses']} deadline misses and "
              f"{realtime['fallback_steps']} fallback slot-steps over {realtime['steps']} steps, "
              f"round trip p50 {realtime['p50_ms']:.2f} ms, p99 {realtime['p99_ms']:.2f} ms")
    print(f"ratio={ratio:.3f}")
    return ratio
