"""Helpers for tests that start real ROS processes: own domain ids, cleanup even on failure."""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

_counter = itertools.count()


def fresh_domain_id() -> int:
    """A ROS domain id of this test's own (10..209), different for every call in a session."""
    return 10 + (os.getpid() * 7 + next(_counter)) % 200


def ros_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


@contextmanager
def process_group(argv: list[str], env: dict[str, str], **kwargs) -> Iterator[subprocess.Popen]:
    """Start ``argv`` in a session of its own; on exit kill the whole group, whatever happened."""
    proc = subprocess.Popen(argv, env=env, start_new_session=True, **kwargs)
    try:
        yield proc
    finally:
        for sig in (signal.SIGINT, signal.SIGKILL):
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    continue
        # Children the launcher started live in sessions of their own: kill them too.
        for pid in _launched_pids(argv):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)


def _launched_pids(argv: list[str]) -> list[int]:
    if "--run-dir" not in argv:
        return []
    pids_file = Path(argv[argv.index("--run-dir") + 1]) / "pids.json"
    if not pids_file.exists():
        return []
    return list(json.loads(pids_file.read_text()).values())


PATIENT = ("--deadline", "10")
"""Launch flags for the tests that compare the stack's decisions with the same policy in process:
they test what is decided, not how fast, so a node slowed by a loaded machine (ten processes on
two cores at a cold start) must not have its slot replaced by the fallback at the 1 s default."""


def launch_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "stack.launch", *args]


def wait_for_line(stream, needle: str, timeout_s: float) -> list[str]:
    """Read ``stream`` line by line until one contains ``needle``; return the lines read."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            raise AssertionError(f"stream ended before {needle!r}:\n" + "".join(lines))
        lines.append(line if isinstance(line, str) else line.decode())
        if needle in lines[-1]:
            return lines
    raise AssertionError(f"{needle!r} not seen within {timeout_s} s:\n" + "".join(lines))


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def replay_in_process(report: dict, env, team) -> list:
    """Run the episodes of a stack's JSON ``report`` (same seeds) in process with ``team`` on
    ``env``, assert every episode's metrics and speed series equal the stack's, and return the
    in-process episodes (to compare with the bag's)."""
    from sim_bridge.metrics import METRIC_KEYS
    from training.rollout import collect_episode

    reference = []
    for episode in report["episodes"]:
        reference.append(collect_episode(env, team, episode["seed"]))
        expected = env.metrics.summary()
        for key in METRIC_KEYS:
            assert episode[key] == expected[key], key
        assert episode["speed_series"] == [
            None if v != v else v for v in env.metrics.speed_series
        ]
    return reference


needs_netns = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("ip") is None,
    reason="network namespaces need root and iproute2",
)
"""Marks a test that creates network namespaces (split hosts)."""


def cav_namespaces() -> set[str]:
    """The network namespaces of this project's launchers that exist now."""
    result = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    return {line.split()[0] for line in result.stdout.splitlines()
            if line.startswith("cav-")}
