"""Faults a new user hit in the stack's launcher and the impairment table, one test each.

- a CAV node that dies during bring-up (another one frozen) ends the launch promptly, non-zero,
  naming the node, with the JSON written and no child left; the last-resort shutdown watchdog
  writes the results it has and exits when shutdown does not finish;
- ``--split-hosts --foxglove``: a WebSocket client in the host's namespace reaches the server in
  the road-side namespace;
- namespaces of a launcher that is gone are removed (``--clean-namespaces``, and at the next
  start); live ones stay;
- a wire relay that dies mid-run stops the run at once, naming the relay and its exit code;
- every output path is checked before anything starts (``/proc`` included);
- ``cav-report impairment --domain-id``: passed to every run; a failed cell is a clear error
  and leaves a marked, not a complete-looking, folder.

Every ROS process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a domain id of its own;
every namespace a test creates is removed at the end of the test, whatever happened.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from subprocess import PIPE

import pytest

from tests.ros_helpers import (
    cav_namespaces,
    fresh_domain_id,
    launch_argv,
    needs_netns,
    pid_alive,
    process_group,
    ros_env,
    wait_for_line,
)


def _wait_for_pids(run_dir: Path, proc: subprocess.Popen, timeout_s: float) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    path = run_dir / "pids.json"
    while time.monotonic() < deadline:
        if path.exists():
            return json.loads(path.read_text())
        assert proc.poll() is None, "the launcher ended before starting its children"
        time.sleep(0.05)
    raise AssertionError(f"no {path} within {timeout_s} s")


# ---------------------------------------------------------------------------------- fault 1
@pytest.mark.ros
@pytest.mark.sumo
def test_a_node_killed_during_bring_up_ends_the_launch_promptly_with_its_json(
    tmp_path: Path,
) -> None:
    """cav_3 SIGKILLed as soon as it exists while cav_1 is frozen (SIGSTOP) before it could
    configure: the launcher stops within a bound, exits 1, names cav_3, writes the JSON (status
    failed) and leaves no child of the run alive."""
    out, run_dir, domain = tmp_path / "out.json", tmp_path / "run", fresh_domain_id()
    argv = launch_argv("--episodes", "1", "--seed", "4", "--policy", "keep", "--json", str(out),
                       "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        pids = _wait_for_pids(run_dir, proc, timeout_s=60)
        os.kill(pids["cav_1"], signal.SIGSTOP)
        os.kill(pids["cav_3"], signal.SIGKILL)
        started = time.monotonic()
        try:
            code = proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail("the launcher did not stop within 120 s of a node's death in bring-up")
        assert time.monotonic() - started < 120
        assert proc.stderr is not None
        err = proc.stderr.read()
    assert code == 1, err
    assert "cav_3 exited with -9 before the first step" in err, err
    report = json.loads(out.read_text())
    assert report["status"] == "failed" and report["episodes"] == []
    assert any("cav_3 exited with -9" in f for f in report["failures"])
    assert not [name for name, pid in pids.items() if pid_alive(pid)]


def test_the_watchdog_fires_only_when_shutdown_has_not_finished() -> None:
    from stack.launch import ShutdownWatchdog

    seen: list[str] = []
    codes: list[int] = []
    dog = ShutdownWatchdog(0.2, seen.append, exit=codes.append)
    dog.arm()
    dog.step("cav_1 (pid 1) to exit after SIGKILL")
    deadline = time.monotonic() + 30
    while not codes and time.monotonic() < deadline:
        time.sleep(0.02)
    assert dog.fired and seen == ["cav_1 (pid 1) to exit after SIGKILL"] and codes == [1]
    calm = ShutdownWatchdog(0.2, seen.append, exit=codes.append)
    calm.arm()
    calm.disarm()
    time.sleep(0.5)
    assert not calm.fired and codes == [1]


@pytest.mark.sumo
def test_the_watchdog_writes_the_json_it_has_and_says_what_shutdown_waited_for(
    tmp_path: Path, capsys,
) -> None:
    """The launcher's last resort, without processes: the JSON (failed, naming the wait) and
    exit 1."""
    from stack.launch import ShutdownWatchdog, Supervisor, parse_args, validate

    out, run_dir = tmp_path / "out.json", tmp_path / "run"
    args = parse_args(["--episodes", "1", "--json", str(out), "--run-dir", str(run_dir)])
    supervisor = Supervisor(args, run_dir, validate(args))
    codes: list[int] = []
    supervisor.watchdog = ShutdownWatchdog(0.2, supervisor._last_resort, exit=codes.append)
    supervisor.watchdog.arm()
    supervisor.watchdog.step("rclpy to shut down")
    deadline = time.monotonic() + 30
    while not codes and time.monotonic() < deadline:
        time.sleep(0.02)
    assert codes == [1]
    report = json.loads(out.read_text())
    assert report["status"] == "failed" and report["episodes"] == []
    assert any("waiting for rclpy to shut down" in f for f in report["failures"])
    err = capsys.readouterr().err
    assert "shutdown did not finish within 0.2 s: it was waiting for rclpy to shut down" in err


# ---------------------------------------------------------------------------------- fault 12
def test_every_output_path_is_checked_before_anything_starts(tmp_path: Path, capsys) -> None:
    from sim_bridge.report import check_writable
    from stack.launch import main

    for flag, bad in (("--json", "/proc/x.json"), ("--plot", "/proc/self/x.png"),
                      ("--record", "/sys/x-bag"), ("--sumo-output", "/proc/x"),
                      ("--run-dir", "/proc/run")):
        assert main([flag, bad, "--episodes", "1"]) == 2, flag
        err = capsys.readouterr().err
        assert f"cav-launch: {flag} {bad} is not writable" in err, err
        assert "Traceback" not in err
    # An existing kernel file that root may "write" is no place for results either.
    with pytest.raises(ValueError, match="--json /proc/sys/kernel/hostname is not writable"):
        check_writable(Path("/proc/sys/kernel/hostname"), "--json")
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(ValueError, match="is not a folder"):
        check_writable(a_file / "deeper" / "x.json", "--json")
    with pytest.raises(ValueError, match=r"--record .* is a file"):
        check_writable(a_file, "--record", folder=True)
    with pytest.raises(ValueError, match=r"--json .* is a folder"):
        check_writable(tmp_path, "--json")
    before = sorted(tmp_path.rglob("*"))
    check_writable(tmp_path / "new" / "deeper" / "x.json", "--json")
    check_writable(tmp_path / "new-bag", "--record", folder=True)
    check_writable(a_file, "--json")
    assert sorted(tmp_path.rglob("*")) == before  # the checks leave nothing behind


# ---------------------------------------------------------------------------------- fault 9
def _impairment(argv: list[str]) -> int:
    from experiments.methods import main

    return main(["impairment", *argv])


def test_the_impairment_table_checks_its_domain(tmp_path: Path, monkeypatch, capsys) -> None:
    assert _impairment(["--out", str(tmp_path), "--domain-id", "300"]) == 2
    assert "--domain-id 300 must be a ROS domain id in [0, 232]" in capsys.readouterr().err
    monkeypatch.setenv("ROS_DOMAIN_ID", "busy")
    assert _impairment(["--out", str(tmp_path)]) == 2
    assert "ROS_DOMAIN_ID 'busy' must be a ROS domain id" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written


@pytest.mark.parametrize("flag", [True, False])
def test_every_run_of_the_table_gets_the_domain_and_a_failed_cell_is_a_clear_error(
    tmp_path: Path, monkeypatch, capsys, flag: bool,
) -> None:
    """``--domain-id`` (or ROS_DOMAIN_ID) reaches every run; a cell that ends failed (a busy
    domain) stops the table: exit 1, a message naming the cell and the reason, no table, and
    the folder marked INCOMPLETE."""
    import experiments.impairment as impairment

    calls: list[tuple[list[str], dict[str, str]]] = []

    def fake_run(argv, env, **_):
        calls.append((argv, env))
        out = Path(argv[argv.index("--json") + 1])
        name = out.stem
        bag = out.with_name(f"{name}-bag")
        bag.mkdir(parents=True)
        (bag / "metadata.yaml").write_text("{}")
        status = "complete" if len(calls) == 1 else "failed"
        out.write_text(json.dumps({"status": status, "failures": [
            "another stack (run abc) is on ROS_DOMAIN_ID=42"] if status == "failed" else [],
            "episodes": []}))
        return subprocess.CompletedProcess(argv, 0 if status == "complete" else 1)

    monkeypatch.setattr(impairment.subprocess, "run", fake_run)
    if flag:
        monkeypatch.setenv("ROS_DOMAIN_ID", "7")
        argv = ["--domain-id", "42"]
    else:
        monkeypatch.setenv("ROS_DOMAIN_ID", "42")
        argv = []
    (tmp_path / "impairment.md").write_text("an earlier table")
    code = _impairment(["--out", str(tmp_path), "--delays", "0,20", "--losses", "0", *argv])
    err = capsys.readouterr().err
    assert code == 1 and len(calls) == 2  # the first cell ran, the second failed: stopped there
    for run_argv, env in calls:
        assert run_argv[run_argv.index("--domain-id") + 1] == "42" and env["ROS_DOMAIN_ID"] == "42"
    assert "cell d20ms-l0: the run ended failed" in err
    assert "another stack (run abc) is on ROS_DOMAIN_ID=42" in err and "Traceback" not in err
    marker = (tmp_path / "INCOMPLETE").read_text()
    assert "cells finished (kept under runs/, reused by the next run): d0ms-l0" in marker
    assert "cells not run or failed: d20ms-l0" in marker
    assert "impairment.md here are not of this run" in marker
    assert not (tmp_path / "impairment.json").exists()


def test_a_cell_the_launcher_refuses_is_a_clear_error_without_traceback(
    tmp_path: Path, capfd,
) -> None:
    """A real ``cav-launch`` that refuses the cell (exit 2, no JSON)."""
    code = _impairment(["--out", str(tmp_path), "--delays", "0", "--losses", "0",
                        "--policy", "no-such-policy", "--domain-id", str(fresh_domain_id())])
    err = capfd.readouterr().err
    assert code == 1
    assert "unknown policy 'no-such-policy'" in err  # cav-launch's own message
    assert "cav-report: impairment: cell d0ms-l0: cav-launch exited with 2 and wrote no " \
           "results" in err
    assert "Traceback" not in err
    assert (tmp_path / "INCOMPLETE").exists() and not (tmp_path / "impairment.md").exists()


# ---------------------------------------------------------------------------------- hosts


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def _add_namespaces(*names: str) -> None:
    for name in names:
        subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True)


# ---------------------------------------------------------------------------------- fault 7
@needs_netns
def test_clean_namespaces_removes_those_of_launchers_gone_and_leaves_live_ones(
    clean_namespaces: None, capsys,
) -> None:
    from stack.launch import main

    dead = _dead_pid()
    stale = {f"cav-0123456789ab-{dead}-road", f"cav-0123456789ab-{dead}-veh",
             f"cav-0123456789ab-{dead}-wire"}
    live = {f"cav-ba9876543210-{os.getpid()}-road", f"cav-ba9876543210-{os.getpid()}-veh"}
    other = {"cav-not-ours"}  # not a launcher's name: never touched
    _add_namespaces(*stale, *live, *other)
    assert main(["--clean-namespaces"]) == 0
    out = capsys.readouterr().out
    assert {line.removeprefix("removed ") for line in out.splitlines()
            if line.startswith("removed ")} >= stale
    remaining = cav_namespaces()
    assert not stale & remaining and live | other <= remaining
    assert main(["--clean-namespaces"]) == 0
    assert "removed" not in capsys.readouterr().out.replace("no namespace", "")


@needs_netns
@pytest.mark.ros
@pytest.mark.sumo
def test_a_killed_split_launcher_s_namespaces_go_at_the_next_start(
    tmp_path: Path, clean_namespaces: None,
) -> None:
    """kill -9 of a split-host launcher leaves its namespaces; the next start (an ordinary run)
    removes them and leaves a live launcher's alone."""
    before = cav_namespaces()
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "50", "--seed", "2", "--policy", "keep", "--split-hosts",
                       "--run-dir", str(tmp_path / "killed"), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        assert proc.stderr is not None
        lines = wait_for_line(proc.stderr, "hosts: road side cav-", timeout_s=120)
        deadline = time.monotonic() + 120
        while not (tmp_path / "killed" / "pids.json").is_file():
            assert time.monotonic() < deadline, "the launcher wrote no pids.json"
            time.sleep(0.2)
        children = json.loads((tmp_path / "killed" / "pids.json").read_text())
        proc.kill()
        proc.wait(timeout=30)
    # the children go with it (SIGTERM from the kernel), though they sit in their own sessions
    pids = [pid for pid in _pids(children) if pid != proc.pid]
    assert pids
    deadline = time.monotonic() + 60
    while any(pid_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [pid for pid in pids if pid_alive(pid)], children
    left = cav_namespaces() - before
    assert len(left) == 2 and all(f"-{proc.pid}-" in ns for ns in left), (left, lines)
    live = f"cav-ba9876543210-{os.getpid()}-road"
    _add_namespaces(live)
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "1", "--seed", "2", "--policy", "keep",
                       "--set", "episode_steps=10", "--run-dir", str(tmp_path / "next"),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        _, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err
    assert "network namespace(s) of launchers that are gone" in err
    assert all(ns in err for ns in left)
    remaining = cav_namespaces()
    assert not left & remaining and live in remaining


# ---------------------------------------------------------------------------------- fault 10
@needs_netns
@pytest.mark.ros
@pytest.mark.sumo
def test_a_dead_wire_relay_stops_the_run_at_once_naming_it(
    tmp_path: Path, clean_namespaces: None,
) -> None:
    before = cav_namespaces()
    out, run_dir, domain = tmp_path / "out.json", tmp_path / "run", fresh_domain_id()
    argv = launch_argv("--episodes", "20", "--seed", "3", "--policy", "keep", "--split-hosts",
                       "--wire", "0:0", "--json", str(out), "--run-dir", str(run_dir),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        assert proc.stderr is not None
        wait_for_line(proc.stderr, "step  20", timeout_s=240)
        relay = json.loads((run_dir / "pids.json").read_text())["wire"]
        os.kill(relay, signal.SIGKILL)
        try:
            code = proc.wait(timeout=90)
        except subprocess.TimeoutExpired:
            pytest.fail("the launcher went on for 90 s after its wire relay died")
        err = proc.stderr.read()
    assert code == 1, err
    message = "the wire relay (stack.wire in cav-"
    assert message in err and f"pid {relay}) exited with -9 during the run" in err, err
    report = json.loads(out.read_text())
    assert report["status"] == "failed"
    assert any(f"pid {relay}) exited with -9" in f for f in report["failures"])
    assert len(report["episodes"]) < 20  # stopped, not run to its end on the fallback
    assert cav_namespaces() == before


# ---------------------------------------------------------------------------------- fault 6
async def _server_info(port: int, proc: subprocess.Popen, timeout_s: float) -> dict:
    import asyncio

    import websockets
    from websockets.typing import Subprotocol

    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}",
                                          subprotocols=[Subprotocol("foxglove.sdk.v1")],
                                          open_timeout=2)
            break
        except (OSError, TimeoutError, websockets.InvalidHandshake):
            if proc.poll() is not None or loop.time() > deadline:
                raise
            await asyncio.sleep(0.3)
    async with ws:
        while True:
            frame = await asyncio.wait_for(ws.recv(), timeout=max(1.0, deadline - loop.time()))
            if isinstance(frame, str) and json.loads(frame)["op"] == "serverInfo":
                return json.loads(frame)


@needs_netns
@pytest.mark.ros
@pytest.mark.sumo
def test_split_hosts_foxglove_is_reachable_from_the_host(
    tmp_path: Path, clean_namespaces: None,
) -> None:
    import asyncio
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "30", "--seed", "2", "--policy", "keep", "--split-hosts",
                       "--foxglove", str(port), "--run-dir", str(tmp_path / "run"),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        assert proc.stderr is not None
        lines = wait_for_line(proc.stderr, "foxglove: connect to", timeout_s=120)
        assert f"foxglove: connect to ws://127.0.0.1:{port} (forwarded to the server on " \
               f"127.0.0.1:{port} in cav-" in lines[-1]
        info = asyncio.run(_server_info(port, proc, timeout_s=120))  # from the host's namespace
        assert info["name"] == "cav-intersection"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=90) == 130


def _pids(value: object) -> list[int]:
    """Every process id in a ``pids.json`` (nested lists and mappings of ints)."""
    if isinstance(value, bool):
        return []
    if isinstance(value, int):
        return [value]
    if isinstance(value, dict):
        return [pid for item in value.values() for pid in _pids(item)]
    if isinstance(value, list):
        return [pid for item in value for pid in _pids(item)]
    return []
