"""The live view: a Foxglove WebSocket server that streams the run's topics as they are published.

An rclpy node subscribes (raw, serialized) to every contract topic and every viewer topic
(:func:`msgs_schema.topics.contract_topics`, :func:`msgs_schema.topics.viz_topics`) and hands
the CDR bytes, unchanged, to a ``foxglove-sdk`` channel per topic whose schema is the type's
``ros2msg`` definition (the one ``rosbags`` writes into bags): Foxglove decodes them as it
decodes a bag's. The server binds to ``127.0.0.1`` unless told otherwise (``host``), and speaks
the Foxglove WebSocket protocol (subprotocol ``foxglove.sdk.v1``; ``foxglove-sdk`` refuses a
client that offers only the older ``foxglove.websocket.v1``, see :data:`LEGACY_SUBPROTOCOL`). A
client that subscribes to a latched topic (the spec, the road) gets its last message again, as a
late ROS subscriber would.

It is a viewer: the bridge does not wait for it, and it exits with the run (the step status says
``run_done``), when the bridge has gone, or on SIGINT/SIGTERM. ``cav-launch --foxglove [PORT]``
starts it; alone: ``cav-foxglove --ros-args -p port:=8765``.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import cast

import foxglove
import rclpy
from foxglove import Channel, Schema
from foxglove.websocket import ChannelView, Client, ServerListener
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from msgs_schema import topics
from msgs_schema.node_params import (
    NodeParameter,
    check_command_line,
    declare_parameters,
    parameters_help,
)
from msgs_schema.ros_types import LATCHED_QOS, MESSAGE_CLASSES, QOS
from sim_bridge.bags import TYPESTORE
from sim_bridge.follow import RunWatch, follow_run
from viz import FOXGLOVE_PORT

SUBPROTOCOL = "foxglove.sdk.v1"
"""The WebSocket subprotocol the server speaks (the Foxglove WebSocket protocol)."""
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
"""The older name of the same protocol (``ws-protocol``, ``foxglove_bridge`` before 3.x).
``foxglove-sdk`` 0.30.3 accepts only ``foxglove.sdk.v1`` and ``foxglove.sdk.v1.1``: it refuses a
client that offers only this one (HTTP 400 ``Missing expected sec-websocket-protocol header``)
and ``start_server`` has no option to accept it, so the server says at start-up what a client
must offer."""
CLIENT_NOTE = (
    f"clients must offer the WebSocket subprotocol {SUBPROTOCOL}: one that offers only "
    f"{LEGACY_SUBPROTOCOL} (an older Foxglove or Lichtblick, a ws-protocol client) is refused "
    "with HTTP 400"
)
"""What the start-up line says about the subprotocol."""

PARAMETERS = (
    NodeParameter("port", FOXGLOVE_PORT, "the WebSocket port to listen on (0: any free one)"),
    NodeParameter("host", "127.0.0.1", "the address to listen on (0.0.0.0: every interface)"),
    NodeParameter("bridge_timeout_s", 5.0,
                  "exit once the bridge has been silent this long, in seconds"),
)
"""The server's ROS parameters (declared from this table; ``cav-foxglove --help`` lists it)."""


def ros2msg_schema(msgtype: str) -> bytes:
    """The ``ros2msg`` schema text of a ROS type: its definition, then every nested type's."""
    text, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
    return text.encode()


class FoxgloveServerNode(Node):
    """Relays every topic of the run to a Foxglove WebSocket server."""

    def __init__(self) -> None:
        super().__init__("foxglove_server")
        values = declare_parameters(self, PARAMETERS)
        self.port = int(values["port"])
        self.host = str(values["host"])
        self.bridge_timeout_s = float(values["bridge_timeout_s"])
        self.specs = topics.contract_topics() + topics.viz_topics()
        self.channels = {
            spec.name: Channel(
                spec.name,
                schema=Schema(name=spec.msgtype, encoding="ros2msg",
                              data=ros2msg_schema(spec.msgtype)),
                message_encoding="cdr",
            )
            for spec in self.specs
        }
        self.latched: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self.server = foxglove.start_server(
            name="cav-intersection", host=self.host, port=self.port,
            server_listener=_Relatch(self),
        )
        self.subs = [
            self.create_subscription(
                MESSAGE_CLASSES[spec.msgtype],
                spec.name,
                # cast: mypy cannot infer a lambda with a default argument (python/mypy#15459)
                cast("Callable[[bytes], None]",
                     lambda data, name=spec.name: self._on_message(name, data)),
                LATCHED_QOS if spec.name in topics.LATCHED_TOPICS else QOS,
                raw=True,
            )
            for spec in self.specs
        ]
        self.watch = RunWatch(self, self.bridge_timeout_s)
        self.get_logger().info(
            f"Foxglove WebSocket server on ws://{self.host}:{self.server.port} "
            f"({len(self.specs)} topics); {CLIENT_NOTE}"
        )

    def _on_message(self, topic: str, data: bytes) -> None:
        if topic in topics.LATCHED_TOPICS:
            with self._lock:
                self.latched[topic] = data
        self.channels[topic].log(data, log_time=time.time_ns())
        self.watch.saw(topic, data)

    def relatch(self, topic: str) -> None:
        """Log a latched topic's last message again (a client has just subscribed to it)."""
        with self._lock:
            data = self.latched.get(topic)
        if data is not None:
            self.channels[topic].log(data, log_time=time.time_ns())


class _Relatch(ServerListener):
    """Server listener: a subscription to a latched topic gets its last message."""

    def __init__(self, node: FoxgloveServerNode) -> None:
        self.node = node

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        if channel.topic in topics.LATCHED_TOPICS:
            self.node.relatch(channel.topic)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-foxglove``."""
    argv = list(argv if argv is not None else sys.argv)
    early = check_command_line("cav-foxglove", argv, parameters_help(
        "cav-foxglove", f"{(__doc__ or '').split(chr(10), 1)[0]}\nNote: {CLIENT_NOTE}.", PARAMETERS,
        f"cav-foxglove --ros-args -p port:={FOXGLOVE_PORT} -p host:=127.0.0.1",
    ))
    if early is not None:
        return early
    rclpy.init(args=argv)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    node = None
    code = 0
    try:
        node = FoxgloveServerNode()
        executor = EventsExecutor()
        executor.add_node(node)
        follow_run(executor, node.watch)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError as exc:  # the server could not start (the port is taken, ...)
        print(f"cav-foxglove: {exc}", file=sys.stderr, flush=True)
        code = 1
    finally:
        if node is not None:
            node.server.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
