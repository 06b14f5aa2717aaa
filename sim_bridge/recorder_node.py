"""The recorder node: every contract topic into a rosbag2 bag (MCAP, zstd, metadata.yaml).

Subscribes to each topic with raw (serialized) messages and writes the CDR bytes unchanged,
stamped with the receive time. Once every subscription has matched a publisher it publishes
``/recorder/ready`` (latched) so the bridge starts stepping only when no message can be lost. It
stops at the end of the run (the step status says ``run_done``), on SIGINT/SIGTERM, or when the
bridge has gone; a ``SIGKILL`` leaves a bag that :func:`sim_bridge.bags.recover_bag` reads back.

Run on its own: ``cav-record --ros-args -p output:=bags/run1``.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Bool

from msgs_schema import topics
from msgs_schema.codec import decode_step_status
from msgs_schema.ros_types import LATCHED_QOS, MESSAGE_CLASSES, QOS
from sim_bridge.bags import BagWriter


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        output = str(self.declare_parameter("output", "bags/run").value)
        self.n_slots = int(self.declare_parameter("n_slots", topics.N_SLOTS).value)
        self.bridge_timeout_s = float(self.declare_parameter("bridge_timeout_s", 5.0).value)
        self.specs = topics.contract_topics(self.n_slots)
        self.bag = BagWriter(Path(output), self.specs)
        self.run_done = False
        self.subs = [
            self.create_subscription(
                MESSAGE_CLASSES[spec.msgtype],
                spec.name,
                lambda data, name=spec.name: self._on_message(name, data),
                QOS,
                raw=True,
            )
            for spec in self.specs
        ]
        self.ready_pub = self.create_publisher(Bool, topics.RECORDER_READY_TOPIC, LATCHED_QOS)
        self.ready = False
        self.last_message: float | None = None
        self.get_logger().info(f"recording {len(self.specs)} topics into {output}")

    def _on_message(self, topic: str, data: bytes) -> None:
        self.last_message = time.monotonic()
        self.bag.write(topic, time.time_ns(), data)
        if topic == topics.STEP_TOPIC:
            status_class = MESSAGE_CLASSES["diagnostic_msgs/msg/DiagnosticArray"]
            if decode_step_status(deserialize_message(data, status_class)).run_done:
                self.run_done = True

    def check_matched(self) -> None:
        if not self.ready and all(sub.get_publisher_count() > 0 for sub in self.subs):
            self.ready = True
            self.ready_pub.publish(Bool(data=True))
            self.get_logger().info("all contract topics matched")

    def bridge_alive(self) -> bool:
        """As :meth:`cav_nodes.cav_node.CavNode.bridge_alive`: gone from the graph, or silent."""
        if self.last_message is None:
            return True
        if self.count_publishers(topics.STEP_TOPIC) == 0:
            return False
        return time.monotonic() - self.last_message < self.bridge_timeout_s


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-record``."""
    rclpy.init(args=argv if argv is not None else sys.argv)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    node = None
    try:
        node = RecorderNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        next_check = 0.0
        while rclpy.ok() and not node.run_done:
            executor.spin_once(timeout_sec=0.1)
            now = time.monotonic()
            if now >= next_check:  # graph queries are costly: twice a second is enough
                node.check_matched()
                if not node.bridge_alive():
                    break
                next_check = now + (0.5 if node.ready else 0.05)
        # Drain what is still queued (the run's last commands).
        end = time.monotonic() + 0.5
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.bag.close()
            node.get_logger().info(f"bag closed: {node.bag.count} messages")
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
