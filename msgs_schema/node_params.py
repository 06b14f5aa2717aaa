"""How the project's nodes declare and document their ROS parameters: one table per node is the
only list of its parameters; ``declare_parameter`` reads it, ``--help`` prints it, and a parameter
given outside ``--ros-args`` is refused before ``rclpy.init`` (rcl would read ``-p`` there as
something else and the node would start with its defaults).

Shared by the vehicle side (:mod:`cav_nodes.cav_node`) and the road side (the bridge, the
recorder, the live viewer); nothing here starts ROS.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

from rcl_interfaces.msg import ParameterDescriptor


class NodeParameter(NamedTuple):
    """One ROS parameter of a node: what its ``declare_parameter`` declares and ``--help`` lists
    (one table per node is the only list of its parameters)."""

    name: str
    default: bool | int | float | str
    description: str
    dynamic_typing: bool = False
    """Accept a value of another type too (``epsilon:=1`` as well as ``epsilon:=1.0``)."""


def declare_parameters(
    node: Any, table: Sequence[NodeParameter], defaults: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node`` (``defaults`` replaces some defaults);
    their values, by name. ``node`` is an ``rclpy.node.Node``."""
    defaults = defaults or {}
    return {
        p.name: node.declare_parameter(
            p.name, defaults.get(p.name, p.default),
            ParameterDescriptor(description=p.description, dynamic_typing=p.dynamic_typing),
        ).value
        for p in table
    }


def yaml_value(value: bool | int | float | str) -> str:
    """A default as it is written after ``NAME:=`` (YAML: ``true``, ``3``, ``2.5``, ``'text'``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    return repr(value)


def parameters_help(
    prog: str, summary: str, table: Sequence[NodeParameter], example: str
) -> str:
    """The ``--help`` text of a node: its options and every ROS parameter with its default."""
    width = max(len("-h, --help"), *(len(p.name) for p in table))
    return "\n".join([
        f"usage: {prog} [-h] [--ros-args -p NAME:=VALUE ...]",
        "",
        summary,
        "",
        "options:",
        f"  {'-h, --help':<{width}}  print this help and exit, starting nothing (default: off)",
        f"  {'--ros-args':<{width}}  ROS arguments follow, up to a lone '--' (default: none: "
        "every parameter at its default)",
        "",
        "ROS parameters, each given after --ros-args as -p NAME:=VALUE (VALUE in YAML):",
        *(f"  {p.name:<{width}}  {p.description} (default: {yaml_value(p.default)})"
          for p in table),
        "",
        f"example: {example}",
        "",
    ])


def check_command_line(prog: str, argv: Sequence[str], help_text: str) -> int | None:
    """Before ``rclpy.init``: print the help (``-h``, ``--help``: 0), or refuse, in one line on
    stderr, an argument outside ``--ros-args`` (2): rcl would take ``-p`` and ``NAME:=VALUE``
    there for something else and the node would start with its defaults. ``None``: go on."""
    args = list(argv[1:])
    if "-h" in args or "--help" in args:
        sys.stdout.write(help_text)
        return 0
    ros = False
    for i, arg in enumerate(args):
        if arg == "--ros-args":
            ros = True
        elif arg == "--":
            ros = False
        elif not ros:
            nxt = args[i + 1] if i + 1 < len(args) else "NAME:=VALUE"
            if arg in ("-p", "--param", "-r", "--remap"):
                hint = f"--ros-args {arg} {nxt}"
            elif ":=" in arg:
                hint = f"--ros-args -p {arg}"
            else:
                hint = "--ros-args -p NAME:=VALUE"
            print(f"{prog}: {arg!r} outside --ros-args: write `{prog} {hint}` "
                  f"(ROS parameters: --ros-args -p NAME:=VALUE; see {prog} --help)",
                  file=sys.stderr, flush=True)
            return 2
    return None
