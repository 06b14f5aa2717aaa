"""Following a run from the side: what the recorder and the live viewer share.

Both subscribe to every topic of the run, raw, and must stop when the run does: when the step
status says ``run_done``, or when the bridge has gone (left the graph, or been silent for
``bridge_timeout_s``: a killed process stays in DDS discovery for a while). :class:`RunWatch`
keeps that state from the messages they see; :func:`follow_run` is their spin loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.serialization import deserialize_message

from msgs_schema import topics
from msgs_schema.records import decode_step_status
from msgs_schema.ros_types import MESSAGE_CLASSES


class RunWatch:
    """What a follower knows of the run: whether it is over, whether the bridge is alive."""

    def __init__(self, node: Any, bridge_timeout_s: float) -> None:
        self.node = node
        self.bridge_timeout_s = bridge_timeout_s
        self.run_done = False
        self.last_message: float | None = None

    def saw(self, topic: str, data: bytes) -> None:
        """A raw message of ``topic`` arrived (latched topics come before the first step and are
        no sign of life; the step status says when the run is done)."""
        if topic not in topics.LATCHED_TOPICS:
            self.last_message = time.monotonic()
        if topic == topics.STEP_TOPIC:
            status_class = MESSAGE_CLASSES["diagnostic_msgs/msg/DiagnosticArray"]
            if decode_step_status(deserialize_message(data, status_class)).run_done:
                self.run_done = True

    def bridge_alive(self) -> bool:
        """As :meth:`cav_nodes.cav_node.CavNode.bridge_alive`: gone from the graph, or silent."""
        if self.last_message is None:
            return True
        if self.node.count_publishers(topics.STEP_TOPIC) == 0:
            return False
        return time.monotonic() - self.last_message < self.bridge_timeout_s


def follow_run(
    executor: Any, watch: RunWatch, on_check: Callable[[], float] = lambda: 0.5,
) -> None:
    """Spin until the run is done or the bridge has gone, then half a second more for what is
    still queued (the run's last commands). ``on_check`` runs every time the bridge is checked
    (graph queries are costly: not every spin) and returns the seconds to the next check."""
    next_check = 0.0
    while rclpy.ok() and not watch.run_done:
        executor.spin_once(timeout_sec=0.1)
        now = time.monotonic()
        if now >= next_check:
            period = on_check()
            if not watch.bridge_alive():
                break
            next_check = now + period
    end = time.monotonic() + 0.5
    while rclpy.ok() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
