"""The raw rclpy baseline of ``cav-bench ros``: one publisher and 8 echo processes.

Each round the publisher sends what the bridge sends per state, with the same message types and
QoS: a ``rosgraph_msgs/Clock`` and a step-status ``diagnostic_msgs/DiagnosticArray``, and for each
of 8 slots a ``nav_msgs/Odometry`` and a ``sensor_msgs/Range``; each echo process answers once it
has both of its slot's messages with a ``geometry_msgs/AccelStamped`` carrying the same stamp, and
the round ends when all 8 answers are in. Nothing else: no simulation, no policy, no decoding.

All processes spin rclpy's default ``SingleThreadedExecutor`` (the raw baseline), or with
``--executor events`` its ``EventsExecutor``, the one the stack's nodes spin (the baseline a
stack on the same executor is compared with as well).

``python -m bench.echo publisher --rounds N --out FILE [--executor events]`` /
``python -m bench.echo echo --slot I [--executor events]``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import cast

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range

from msgs_schema import topics
from msgs_schema.ros_types import QOS
from msgs_schema.topics import N_SLOTS

ECHO_SLOTS = N_SLOTS


EXECUTORS = {"default": SingleThreadedExecutor, "events": EventsExecutor}
"""The executors ``--executor`` names."""


def run_echo(slot: int, executor_name: str = "default") -> None:
    node = rclpy.create_node(f"echo_{slot}")
    pub = node.create_publisher(AccelStamped, f"/bench_{slot}/cmd", QOS)
    done = {"stop": False}
    pending: dict[tuple[int, int], str] = {}
    last = {"t": time.monotonic()}

    def on_message(msg: Odometry | Range, vehicle: str) -> None:
        last["t"] = time.monotonic()
        if vehicle == "stop":
            done["stop"] = True
            return
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        if key not in pending:
            pending[key] = vehicle
            return
        del pending[key]
        reply = AccelStamped()
        reply.header.stamp = msg.header.stamp
        reply.header.frame_id = vehicle
        pub.publish(reply)

    # rclpy leaves create_subscription's msg_type unannotated, so its callback's message type
    # (a TypeVar) is never bound and a lambda's parameter has no attributes for mypy.
    node.create_subscription(
        Odometry, f"/bench_{slot}/odom", lambda m: on_message(m, m.child_frame_id), QOS  # type: ignore[attr-defined]
    )
    node.create_subscription(
        Range, f"/bench_{slot}/range", lambda m: on_message(m, m.header.frame_id), QOS  # type: ignore[attr-defined]
    )
    executor = EXECUTORS[executor_name]()
    executor.add_node(node)
    while rclpy.ok() and not done["stop"]:
        executor.spin_once(timeout_sec=0.5)
        if time.monotonic() - last["t"] > 30.0:  # the publisher is gone: do not linger
            break
    node.destroy_node()


def run_publisher(rounds: int, out: str, timeout_s: float, executor_name: str = "default") -> None:
    node = rclpy.create_node("echo_publisher")
    pubs = [node.create_publisher(Odometry, f"/bench_{i}/odom", QOS) for i in range(ECHO_SLOTS)]
    range_pubs = [
        node.create_publisher(Range, f"/bench_{i}/range", QOS) for i in range(ECHO_SLOTS)
    ]
    clock_pub = node.create_publisher(Clock, "/bench/clock", QOS)
    status_pub = node.create_publisher(DiagnosticArray, "/bench/step", QOS)
    answered: set[int] = set()
    current = {"stamp": -1}

    def on_cmd(msg: AccelStamped, slot: int) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp == current["stamp"]:
            answered.add(slot)

    subs = [
        node.create_subscription(
            AccelStamped,
            f"/bench_{i}/cmd",
            # cast: mypy cannot infer a lambda with a default argument (python/mypy#15459)
            cast("Callable[[AccelStamped], None]", lambda m, s=i: on_cmd(m, s)),
            QOS,
        )
        for i in range(ECHO_SLOTS)
    ]
    executor = EXECUTORS[executor_name]()
    executor.add_node(node)
    start = time.monotonic()
    while not (
        all(p.get_subscription_count() >= 1 for p in pubs + range_pubs)
        and all(s.get_publisher_count() >= 1 for s in subs)
    ):
        if time.monotonic() - start > timeout_s:
            raise TimeoutError("echo processes did not match")
        executor.spin_once(timeout_sec=0.05)
    latencies = []
    begin = time.perf_counter()
    for k in range(rounds):
        stamp = topics.step_stamp_ns(k, 0.1)
        current["stamp"] = stamp
        answered.clear()
        sent = time.perf_counter()
        sec, nanosec = divmod(stamp, 1_000_000_000)
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = sec, nanosec
        clock_pub.publish(clock)
        status = DiagnosticArray()
        status.header.stamp = clock.clock
        status_pub.publish(status)
        for slot, pub in enumerate(pubs):
            msg = Odometry()
            msg.header.stamp = clock.clock
            msg.header.frame_id = "junction"
            msg.child_frame_id = f"veh_{slot}"
            pub.publish(msg)
            gap = Range()
            gap.header.stamp = clock.clock
            gap.header.frame_id = f"veh_{slot}"
            range_pubs[slot].publish(gap)
        while len(answered) < ECHO_SLOTS:
            executor.spin_once(timeout_sec=1.0)
        latencies.append(time.perf_counter() - sent)
    elapsed = time.perf_counter() - begin
    for pub in pubs:
        stop = Odometry()
        stop.child_frame_id = "stop"
        pub.publish(stop)
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    with open(out, "w") as f:
        json.dump({"rounds": rounds, "elapsed_s": elapsed, "latencies_s": latencies}, f)
    node.destroy_node()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("role", choices=("publisher", "echo"))
    parser.add_argument("--slot", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=400)
    parser.add_argument("--out", default="echo.json")
    parser.add_argument("--timeout", type=float, default=120.0)
    parser.add_argument("--executor", choices=tuple(EXECUTORS), default="default")
    args = parser.parse_args(argv)
    rclpy.init()
    try:
        if args.role == "echo":
            run_echo(args.slot, args.executor)
        else:
            run_publisher(args.rounds, args.out, args.timeout, args.executor)
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
