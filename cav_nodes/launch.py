"""``cav-launch``: the whole decentralised stack as separate OS processes.

Starts the recorder (with ``--record``), one CAV node per slot and the SUMO bridge; sets a ROS
domain id and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the user chose otherwise; the
bridge waits until every publisher and subscription has matched before the first step. Shows
progress (episode, step, mean speed, collisions), stops everything cleanly on Ctrl-C, exits
non-zero when a node fails, and with ``--restart`` restarts a CAV node that dies. At the end it
prints the metrics table (the one of ``cav-eval`` plus ``fallback_steps``, ``late_commands`` and
``invalid_commands``) and writes JSON and PNG like ``cav-eval``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from cav_nodes.policies import POLICIES, resolve_policy
from msgs_schema.topics import N_SLOTS
from sim_bridge.config import EnvConfig, parse_overrides
from sim_bridge.metrics import METRIC_KEYS
from sim_bridge.report import format_table, mean_record, plot_run
from sim_bridge.scenario import generate

ROS_EXTRA_KEYS = ("fallback_steps", "late_commands", "invalid_commands")


@dataclass
class Child:
    """One started process and what it is."""

    name: str
    argv: list[str]
    log_path: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    log: IO[bytes] | None = None

    def start(self, env: dict[str, str]) -> None:
        if self.log_path is not None:
            self.log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            self.argv,
            env=env,
            stdout=subprocess.PIPE if self.log is None else self.log,
            stderr=subprocess.STDOUT if self.log is not None else None,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops the children
        )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)


@dataclass
class LaunchResult:
    code: int
    results: dict[str, Any] | None
    failures: list[str] = field(default_factory=list)
    restarts: dict[str, int] = field(default_factory=dict)


def ros_environment(domain_id: int | None) -> dict[str, str]:
    """The children's environment: a domain id of this run's own and localhost-only discovery,
    unless the user set them."""
    env = dict(os.environ)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    elif "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 200)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _params(**values: Any) -> list[str]:
    argv = ["--ros-args"]
    for name, value in values.items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        elif isinstance(value, float):
            value = repr(value)
        elif isinstance(value, str):
            value = "'" + value.replace("'", "''") + "'"  # a YAML string, whatever it holds
        argv += ["-p", f"{name}:={value}"]
    return argv


def build_children(args: argparse.Namespace, run_dir: Path, config: EnvConfig) -> list[Child]:
    """The processes of one run: recorder, CAV nodes, bridge (in start order)."""
    files = generate(config.scenario, step_length_s=config.step_length_s)
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    children = []
    if args.record:
        children.append(
            Child("recorder", [py, "-m", "sim_bridge.recorder_node",
                               *_params(output=str(args.record))], logs / "recorder.log")
        )
    for slot in range(N_SLOTS):
        children.append(
            Child(
                f"cav_{slot}",
                [py, "-m", "cav_nodes.cav_node", *_params(
                    slot=slot,
                    seed=args.seed,
                    policy=args.policy,
                    epsilon=float(args.epsilon),
                    network_seed=args.network_seed,
                    junction_entry_m=float(files.junction_entry_m),
                    position_scale_m=float(config.scenario.arm_length_m),
                    speed_scale_mps=float(config.scenario.speed_limit_mps),
                    step_length_s=float(config.step_length_s),
                    mask_min_gap_m=float(config.mask_min_gap_m),
                    stop_margin_m=float(
                        config.stop_margin_m if config.safety_shield else -1.0
                    ),
                )],
                logs / f"cav_{slot}.log",
            )
        )
    overrides = {k: v for k, v in args.overrides.items()}
    children.append(
        Child(
            "bridge",
            [py, "-m", "sim_bridge.bridge_node", *_params(
                episodes=args.episodes,
                seed=args.seed,
                density=float(args.density),
                mode=args.mode,
                cav_driver="sumo" if args.policy == "sumo" else "policy",
                expect_recorder=bool(args.record),
                results_path=str(run_dir / "bridge_results.json"),
                sumo_output_dir=str(args.sumo_output or ""),
                command_deadline_s=float(args.deadline),
                config_json=json.dumps(overrides),
            )],
            None,
        )
    )
    return children


def _reader(stream: IO[bytes], lines: list[dict[str, Any]], echo: IO[str]) -> None:
    for raw in iter(stream.readline, b""):
        text = raw.decode(errors="replace").rstrip()
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError:
            print(f"[bridge] {text}", file=echo, flush=True)


def run_stack(args: argparse.Namespace, run_dir: Path) -> LaunchResult:
    """Start every process, supervise them until the bridge ends, stop them all."""
    config = EnvConfig.from_kwargs(density=args.density, **args.overrides)
    env = ros_environment(args.domain_id)
    children = build_children(args, run_dir, config)
    bridge = children[-1]
    events: list[dict[str, Any]] = []
    result = LaunchResult(code=0, results=None)
    interrupted = False
    previous_handler = signal.getsignal(signal.SIGINT)

    def on_sigint(*_: object) -> None:
        nonlocal interrupted
        interrupted = True

    signal.signal(signal.SIGINT, on_sigint)
    print(f"[launch] ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']} "
          f"ROS_AUTOMATIC_DISCOVERY_RANGE={env['ROS_AUTOMATIC_DISCOVERY_RANGE']} "
          f"logs in {run_dir / 'logs'}", file=sys.stderr, flush=True)
    try:
        for child in children:
            child.start(env)
        _write_pids(run_dir, children)
        reader = threading.Thread(
            target=_reader, args=(bridge.proc.stdout, events, sys.stderr), daemon=True
        )
        reader.start()
        seen = 0
        while bridge.alive() and not interrupted:
            time.sleep(0.05)
            seen = _show_progress(events, seen, args.episodes)
            for child in children[:-1]:
                if child.alive() or _finished_normally(child):
                    continue
                result.failures.append(f"{child.name} exited with {child.proc.returncode}")
                if args.restart and child.name.startswith("cav_"):
                    child.restarts += 1
                    print(f"[launch] {child.name} died (code {child.proc.returncode}); "
                          f"restarting", file=sys.stderr, flush=True)
                    child.start(env)
                    _write_pids(run_dir, children)
                elif not args.restart or child.name == "recorder":
                    print(f"[launch] {child.name} failed (code {child.proc.returncode}); "
                          "stopping the run", file=sys.stderr, flush=True)
                    interrupted = True
                    break
        reader.join(timeout=5)
        _show_progress(events, seen, args.episodes)
        if interrupted:
            result.code = 130 if not result.failures else 1
        elif bridge.proc.returncode != 0:
            result.failures.append(f"bridge exited with {bridge.proc.returncode}")
            result.code = 1
        _stop(children, grace_s=0.0 if interrupted else 15.0)
        results_path = run_dir / "bridge_results.json"
        if results_path.exists() and result.code == 0:
            result.results = json.loads(results_path.read_text())
        if result.failures and not args.restart:
            result.code = result.code or 1
    finally:
        _stop(children, grace_s=0.0)
        signal.signal(signal.SIGINT, previous_handler)
        for child in children:
            if child.log is not None:
                child.log.close()
    result.restarts = {c.name: c.restarts for c in children if c.restarts}
    return result


def _write_pids(run_dir: Path, children: Sequence[Child]) -> None:
    """``pids.json``: the process id of every child, for whoever supervises or tests the run."""
    pids = {c.name: c.proc.pid for c in children if c.proc is not None}
    tmp = run_dir / "pids.json.tmp"
    tmp.write_text(json.dumps(pids))
    tmp.replace(run_dir / "pids.json")


def _finished_normally(child: Child) -> bool:
    """Nodes exit 0 only when the run is over (or the bridge has gone): not a failure."""
    return child.proc.returncode == 0


def _stop(children: Sequence[Child], grace_s: float) -> None:
    """Let the children finish on their own for ``grace_s``, then SIGINT, then SIGKILL."""
    deadline = time.monotonic() + grace_s
    while any(c.alive() for c in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    for child in children:
        child.signal(signal.SIGINT)
    deadline = time.monotonic() + 10.0
    while any(c.alive() for c in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    for child in children:
        child.signal(signal.SIGKILL)
        if child.proc is not None:
            child.proc.wait()


def _show_progress(events: list[dict[str, Any]], seen: int, episodes: int) -> int:
    for event in events[seen:]:
        kind = event.get("event")
        if kind == "progress":
            speed = event["mean_speed"]
            print(f"[launch] episode {event['episode'] + 1}/{episodes} step {event['step']:3d} "
                  f"mean speed {speed if speed is None else round(speed, 2)} m/s, "
                  f"collisions {event['collisions']}", file=sys.stderr, flush=True)
        elif kind == "matched":
            print(f"[launch] all topics matched after {event['after_s']} s; stepping",
                  file=sys.stderr, flush=True)
        elif kind == "error":
            print(f"[launch] bridge error: {event['message']}", file=sys.stderr, flush=True)
    return len(events)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="cav-launch", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--density", type=float, default=150.0)
    parser.add_argument("--policy", default="keep", help=f"one of {', '.join(POLICIES)}")
    parser.add_argument("--epsilon", type=float, default=0.0)
    parser.add_argument("--network-seed", type=int, default=0)
    parser.add_argument("--record", type=Path, help="record a rosbag2 bag into this new folder")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: derived)")
    parser.add_argument("--deadline", type=float, default=1.0,
                        help="lockstep: seconds to wait for commands before the fallback")
    parser.add_argument("--restart", action="store_true", help="restart CAV nodes that die")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path)
    parser.add_argument("--sumo-output", type=Path)
    parser.add_argument("--run-dir", type=Path, default=None, help="logs and bridge results")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-launch``."""
    args = parse_args(argv)
    try:
        args.overrides = parse_overrides(args.set)
        args.policy = resolve_policy(args.policy)
        if args.policy not in POLICIES and not Path(args.policy).is_dir():
            raise ValueError(
                f"unknown policy {args.policy!r}: expected one of {POLICIES} or a checkpoint"
            )
        if Path(args.policy).is_dir():
            from cav_nodes.checkpoint import load_checkpoint

            load_checkpoint(Path(args.policy))  # fail here, not in 8 node processes
            args.policy = str(Path(args.policy).resolve())
        if args.episodes < 1:
            raise ValueError(f"--episodes {args.episodes} must be >= 1")
        if args.record is not None and args.record.exists():
            raise ValueError(f"--record {args.record} exists already; bags are never overwritten")
        EnvConfig.from_kwargs(density=args.density, **args.overrides)
    except ValueError as exc:
        print(f"cav-launch: {exc}", file=sys.stderr)
        return 2
    run_dir = args.run_dir or Path("out") / "launch" / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    result = run_stack(args, run_dir)
    for failure in result.failures:
        print(f"[launch] {failure}", file=sys.stderr)
    if result.restarts:
        print(f"[launch] restarts: {result.restarts}", file=sys.stderr)
    if result.results is None:
        print("[launch] no results (the run did not finish)", file=sys.stderr)
        return result.code or 1
    records = result.results["episodes"]
    print(format_table(records, extra_keys=ROS_EXTRA_KEYS,
                       title=f"policy={args.policy} density={args.density:g} (ROS stack, "
                             f"{args.mode})"))
    if args.json:
        report = {
            "policy": args.policy,
            "mode": args.mode,
            "config": result.results["config"],
            "episodes": records,
            "mean": mean_record(records, [*METRIC_KEYS, *ROS_EXTRA_KEYS]),
            "deadline_misses": result.results["deadline_misses"],
            "restarts": result.restarts,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1, allow_nan=False))
        print(f"[launch] wrote {args.json}", file=sys.stderr)
    if args.plot:
        files = generate(EnvConfig.from_kwargs(density=args.density, **args.overrides).scenario)
        plot_run(records, result.results["snapshot"], files.net, args.plot,
                 title=f"{args.policy}, {args.density:g} veh/h/lane",
                 snapshot_time_s=result.results["snapshot_time_s"])
        print(f"[launch] wrote {args.plot}", file=sys.stderr)
    return result.code


if __name__ == "__main__":
    raise SystemExit(main())
