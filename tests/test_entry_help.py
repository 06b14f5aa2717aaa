"""The command lines of the four node entry points (``cav-record``, ``cav-node``, ``cav-bridge``,
``cav-foxglove``):

- ``--help`` and ``-h`` print the usage and every ROS parameter the node declares, with its
  default, and exit 0 without starting a node or creating anything (before, ``cav-record --help``
  started recording into ``./bags/run``). The declared parameters are read from the real node
  classes (their ``declare_parameter`` calls, spied on), not from the help's own table;
- a ``-p`` or ``NAME:=VALUE`` outside ``--ros-args`` is refused with one line saying how to write
  it, exit 2, before ``rclpy.init`` (before, rcl took it for something else and the node started
  with its defaults);
- the Foxglove server says at start-up which WebSocket subprotocol a client must offer:
  ``foxglove-sdk`` 0.30.3 refuses a client that offers only ``foxglove.websocket.v1`` (HTTP 400)
  and has no option to accept it; a client offering ``foxglove.sdk.v1`` connects.
"""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ros_helpers import fresh_domain_id, process_group, ros_env, wait_for_line

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ENTRY_POINTS = {
    "cav-record": "sim_bridge.recorder_node",
    "cav-node": "cav_nodes.cav_node",
    "cav-bridge": "sim_bridge.bridge_node",
    "cav-foxglove": "viz.foxglove_server",
}
"""Console script -> module (``pyproject.toml``'s ``[project.scripts]``)."""

_SPY = r"""
import json, sys, types
import rclpy
from rclpy.node import Node

declared = []
original = Node.declare_parameter


def spy(self, name, value=None, *args, **kwargs):
    caller = sys._getframe(1).f_globals.get("__name__", "")
    if not caller.startswith("rclpy"):  # not rclpy's own (use_sim_time, ...) on every node
        declared.append([name, value])
    return original(self, name, value, *args, **kwargs)


class Stop(Exception):
    pass


def stop(*args, **kwargs):
    raise Stop


Node.declare_parameter = spy
import cav_nodes.cav_node as cav_node
import sim_bridge.bridge_node as bridge_node
import sim_bridge.recorder_node as recorder_node
import viz.foxglove_server as foxglove_server

bridge_node.EnvConfig = types.SimpleNamespace(from_kwargs=stop)  # after its declarations: no SUMO
foxglove_server.foxglove = types.SimpleNamespace(start_server=stop)  # and no server
rclpy.init(args=["spy"])
out = {}
try:
    for entry, make in (("cav-record", recorder_node.RecorderNode),
                        ("cav-node", lambda: cav_node.CavNode(0)),
                        ("cav-bridge", bridge_node.BridgeNode),
                        ("cav-foxglove", foxglove_server.FoxgloveServerNode)):
        declared.clear()
        try:
            node = make()
            node.destroy_node()
        except Stop:
            pass
        out[entry] = list(declared)
finally:
    rclpy.try_shutdown()
print(json.dumps(out))
"""
"""Constructs each node class with ``declare_parameter`` spied on; prints what each declared."""


@pytest.fixture(scope="module")
def declared() -> dict[str, list[tuple[str, object]]]:
    """Per entry point, the ``(name, default)`` of every parameter its node declares."""
    result = subprocess.run([sys.executable, "-c", _SPY], env=ros_env(fresh_domain_id()),
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert set(out) == set(ENTRY_POINTS)
    for entry, params in out.items():
        assert len(params) >= 3, (entry, params)
    return {entry: [(name, value) for name, value in params] for entry, params in out.items()}


def _yaml(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f"'{value}'"
    return repr(value)


def _run(argv: list[str], cwd: Path, timeout_s: float = 60) -> tuple[int, str, str]:
    """Run ``argv`` in ``cwd`` on a ROS domain of its own; its whole group is killed on exit.
    A run that does not end by itself (a node that started) counts as a failure."""
    with process_group(argv, ros_env(fresh_domain_id()), cwd=cwd, stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE, text=True) as proc:
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{argv} did not exit within {timeout_s} s: it started a node")
    return proc.returncode, out, err


@pytest.mark.ros
@pytest.mark.timeout(180)
@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_help_lists_every_declared_parameter_and_starts_nothing(
    entry: str, declared, tmp_path: Path
) -> None:
    code, out, err = _run([str(BIN / entry), "--help"], tmp_path)
    assert code == 0, err
    assert out.startswith(f"usage: {entry} "), out
    assert "--ros-args -p NAME:=VALUE" in out
    lines = out.splitlines()
    for name, default in declared[entry]:
        rows = [line for line in lines if line.split()[:1] == [name]]
        assert len(rows) == 1, (name, out)
        assert rows[0].endswith(f"(default: {_yaml(default)})"), rows[0]
        assert len(rows[0].split(maxsplit=1)) == 2, rows[0]  # with a description
    for option in ("-h, --help", "--ros-args"):
        (row,) = [line for line in lines if line.strip().startswith(option)]
        assert "(default: " in row
    assert list(tmp_path.iterdir()) == []  # no bags/, no log, nothing
    assert "rclpy" not in err and "[INFO]" not in err, err


@pytest.mark.ros
@pytest.mark.timeout(180)
@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_short_help_as_a_module_too(entry: str, tmp_path: Path) -> None:
    code, out, err = _run([sys.executable, "-m", ENTRY_POINTS[entry], "-h"], tmp_path)
    assert code == 0, err
    assert out.startswith(f"usage: {entry} "), out
    assert list(tmp_path.iterdir()) == []


@pytest.mark.ros
@pytest.mark.timeout(180)
@pytest.mark.parametrize(
    ("entry", "args", "fix"),
    [
        ("cav-record", ["-p", "markers:=false"], "cav-record --ros-args -p markers:=false"),
        ("cav-record", ["output:=bags/x"], "cav-record --ros-args -p output:=bags/x"),
        ("cav-node", ["-p", "slot:=3"], "cav-node --ros-args -p slot:=3"),
        ("cav-bridge", ["-p", "episodes:=2"], "cav-bridge --ros-args -p episodes:=2"),
        ("cav-foxglove", ["port:=0"], "cav-foxglove --ros-args -p port:=0"),
    ],
)
def test_a_parameter_outside_ros_args_is_refused_before_anything_starts(
    entry: str, args: list[str], fix: str, tmp_path: Path
) -> None:
    code, out, err = _run([str(BIN / entry), *args], tmp_path)
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{entry}: ") and f"`{fix}`" in lines[0], lines[0]
    assert "--ros-args -p NAME:=VALUE" in lines[0]
    assert out == ""
    assert list(tmp_path.iterdir()) == []


def test_check_command_line_reads_ros_args_sections(capsys) -> None:
    from msgs_schema.node_params import check_command_line

    go_on = [
        ["prog"],
        ["prog", "--ros-args", "-p", "markers:=false", "-r", "__node:=rec"],
        ["prog", "--ros-args", "-p", "a:=1", "--", "--ros-args", "-p", "b:=2"],
    ]
    for argv in go_on:
        assert check_command_line("prog", argv, "HELP\n") is None, argv
    refused = [
        ["prog", "--ros-args", "-p", "a:=1", "--", "-p", "b:=2"],  # after '--': outside again
        ["prog", "--output", "x"],  # not a parameter either: refused, not ignored
        ["prog", "-p"],
    ]
    for argv in refused:
        assert check_command_line("prog", argv, "HELP\n") == 2, argv
    err = capsys.readouterr().err.splitlines()
    assert len(err) == len(refused)
    assert all("--ros-args -p NAME:=VALUE" in line for line in err)
    assert check_command_line("prog", ["prog", "--ros-args", "-p", "a:=1", "--help"], "H\n") == 0
    assert capsys.readouterr().out == "H\n"


def test_every_node_uses_the_one_implementation_of_the_helpers() -> None:
    import cav_nodes.cav_node as vehicle
    import msgs_schema.node_params as shared
    import sim_bridge.bridge_node as bridge
    import sim_bridge.recorder_node as recorder
    import viz.foxglove_server as viewer

    for module in (vehicle, bridge, recorder, viewer):
        for name in ("NodeParameter", "declare_parameters", "parameters_help",
                     "check_command_line"):
            assert getattr(module, name) is getattr(shared, name), (module.__name__, name)


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_foxglove_server_names_the_subprotocol_a_client_needs(tmp_path: Path) -> None:
    import websockets

    argv = [sys.executable, "-m", "viz.foxglove_server", "--ros-args", "-p", "port:=0"]
    with process_group(argv, ros_env(fresh_domain_id()), cwd=tmp_path, stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True) as proc:
        lines = wait_for_line(proc.stdout, "Foxglove WebSocket server on ws://", 60)
        line = lines[-1]
        assert "foxglove.sdk.v1" in line and "foxglove.websocket.v1" in line, line
        match = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        assert match, line
        url = f"ws://127.0.0.1:{match.group(1)}"

        async def attempt(subprotocols: list[str]) -> tuple[str | None, str]:
            async with websockets.connect(url, subprotocols=subprotocols,
                                          open_timeout=10) as ws:
                return ws.subprotocol, json.loads(await asyncio.wait_for(ws.recv(), 10))["op"]

        with pytest.raises(websockets.InvalidStatus) as refused:
            asyncio.run(attempt(["foxglove.websocket.v1"]))
        assert refused.value.response.status_code == 400
        assert asyncio.run(attempt(["foxglove.sdk.v1"])) == ("foxglove.sdk.v1", "serverInfo")
        assert asyncio.run(attempt(["foxglove.websocket.v1", "foxglove.sdk.v1"])) == (
            "foxglove.sdk.v1", "serverInfo")
        assert proc.poll() is None  # still serving
