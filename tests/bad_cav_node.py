"""A misbehaving CAV node for the fault tests: answers slots 0-3 with bad commands.

slot 0: NaN acceleration; slot 1: 0.7 m/s^2 (not a level); slot 2: the previous state's stamp
(stale); slot 3: the right stamp for the wrong vehicle. It subscribes like a real node, and
reports its side of the matching per slot as a real node does, so the bridge's start-up matching
sees it; ``--silent-wiring`` leaves the reports out, as a node that never matched its side.
"""

from __future__ import annotations

import math
import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Range
from std_msgs.msg import String

from cav_core.spec import RunDescription
from msgs_schema import topics
from msgs_schema.codec import decode_odometry, decode_step_status, encode_command
from msgs_schema.ros_types import LATCHED_QOS, QOS
from msgs_schema.wiring import NodeWiring


def main() -> None:
    rclpy.init()
    node = rclpy.create_node("bad_cav")
    pubs = [node.create_publisher(AccelStamped, topics.cmd_topic(i), QOS) for i in range(4)]
    last_stamp = {i: None for i in range(4)}
    done = {"run": False}

    def on_odom(msg: Odometry, slot: int) -> None:
        reading = decode_odometry(msg)
        if reading.vehicle_id is None:
            return
        stamp = reading.stamp_ns
        if slot == 0:
            cmd = encode_command(stamp, reading.vehicle_id, 3)
            cmd.accel.linear.x = math.nan
        elif slot == 1:
            cmd = encode_command(stamp, reading.vehicle_id, 3)
            cmd.accel.linear.x = 0.7
        elif slot == 2:
            previous = last_stamp[2]
            last_stamp[2] = stamp
            if previous is None:
                return
            cmd = encode_command(previous, reading.vehicle_id, 3)
        else:
            cmd = encode_command(stamp, "not-" + reading.vehicle_id, 3)
        pubs[slot].publish(cmd)

    def on_status(msg: DiagnosticArray) -> None:
        if decode_step_status(msg).run_done:
            done["run"] = True

    def on_spec(msg: String) -> None:
        run["id"] = RunDescription.run_id_of(msg.data)

    run = {"id": ""}
    inputs: dict[int, list] = {}
    for i in range(4):
        inputs[i] = [
            node.create_subscription(
                Odometry, topics.odom_topic(i), lambda m, s=i: on_odom(m, s), QOS
            ),
            node.create_subscription(Range, topics.front_gap_topic(i), lambda m: None, QOS),
            # As every CAV node under the shield: the junction state (its deferred flag).
            node.create_subscription(DiagnosticArray, topics.JUNCTION_TOPIC, lambda m: None, QOS),
        ]
    node.create_subscription(DiagnosticArray, topics.STEP_TOPIC, on_status, QOS)
    node.create_subscription(String, topics.SPEC_TOPIC, on_spec, LATCHED_QOS)
    wiring_pub = node.create_publisher(String, topics.CAV_WIRING_TOPIC, LATCHED_QOS)
    reported: dict[int, NodeWiring] = {}
    silent = "--silent-wiring" in sys.argv
    while rclpy.ok() and not done["run"]:
        rclpy.spin_once(node, timeout_sec=0.05)
        for i in range(4) if run["id"] and not silent else ():
            report = NodeWiring.observe(run["id"], i, pubs[i], inputs[i])
            if report != reported.get(i):
                wiring_pub.publish(String(data=report.to_json()))
                reported[i] = report
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
