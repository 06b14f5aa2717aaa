"""Following a run from the side: what the recorder and the live viewer share.

Both subscribe to every topic of the run, raw, and must stop when the run does: when the step
status says ``run_done``, or when the bridge has gone (left the graph, or been silent for
``bridge_timeout_s``: a killed process stays in DDS discovery for a while). :class:`RunWatch`
keeps that state from the messages they see; :func:`follow_run` is their spin loop. A follower
asked to stop (``RunWatch.stop_requested``: the recorder's SIGINT) leaves the loop at once.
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

DRAIN_QUIET_S = 0.5
"""After the run: a follower stops once no message has come for this long..."""
DRAIN_MAX_S = 15.0
"""...or after this long at most."""


class RunWatch:
    """What a follower knows of the run: whether it is over, whether the bridge is alive."""

    def __init__(self, node: Any, bridge_timeout_s: float) -> None:
        self.node = node
        self.bridge_timeout_s = bridge_timeout_s
        self.run_done = False
        self.last_message: float | None = None
        self.stop_requested: Callable[[], bool] = lambda: False
        """Whether the follower was asked to stop (a signal): :func:`follow_run` returns at once,
        without draining."""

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
    """Spin until the run is done or the bridge has gone, then until what is still queued has
    arrived (the topics quiet for :data:`DRAIN_QUIET_S`, at most :data:`DRAIN_MAX_S`).
    ``on_check`` runs every time the bridge is checked (graph queries are costly: not every
    spin) and returns the seconds to the next check."""
    next_check = 0.0
    while rclpy.ok() and not watch.run_done:
        if watch.stop_requested():
            return
        executor.spin_once(timeout_sec=0.1)
        now = time.monotonic()
        if now >= next_check:
            period = on_check()
            if not watch.bridge_alive():
                break
            next_check = now + period
    # What is still queued: the run's last states and commands arrive on several topics, and a
    # follower that lags (a loaded machine) sees the final step status before the rest. Spin
    # until the topics have been quiet for DRAIN_QUIET_S (at most DRAIN_MAX_S).
    cap = time.monotonic() + DRAIN_MAX_S
    while rclpy.ok() and time.monotonic() < cap and not watch.stop_requested():
        executor.spin_once(timeout_sec=0.05)
        last = watch.last_message
        if last is None or time.monotonic() - last > DRAIN_QUIET_S:
            break
