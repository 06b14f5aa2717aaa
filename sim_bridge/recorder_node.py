"""The recorder node: every contract topic into a rosbag2 bag (MCAP, zstd, metadata.yaml).

With ``markers`` (the default) it also records what a viewer draws (``/intersection/road``,
``/intersection/markers``, ``/intersection/metrics``, ``/cav_<i>/pose``), so a bag opens in
Foxglove with its 3D view and ``cav-bag render`` can animate it; ``markers:=false`` keeps
training bags lean.

Subscribes to each topic with raw (serialized) messages and writes the CDR bytes unchanged,
stamped with the receive time, the latched ``/intersection/spec`` included, so every bag carries
the spec and configuration of the run that made it. A managed (lifecycle) node: ``configure``
opens the bag (refusing an existing folder) and subscribes, ``activate`` lets it announce
readiness; alone (``autostart``, the default) it takes both transitions itself, ``cav-launch``
drives them. Once active and every subscription has matched a publisher it publishes
``/recorder/ready`` (latched) so the bridge starts stepping only when no message can be lost. It
stops at the end of the run (the step status says ``run_done``), on SIGINT/SIGTERM, or when the
bridge has gone; a ``SIGKILL`` leaves a bag that :func:`sim_bridge.bags.recover_bag` reads back.
SIGINT and SIGTERM do not interrupt it where it is: the first asks the spin loop to stop, and
any further one (Ctrl-C pressed twice, a launcher signalling again) is ignored with a note while
the bag is closed, so ``metadata.yaml`` is always written. While it records, the bag holds the
writer's lock (:data:`sim_bridge.bags.LOCK_NAME`), so a recovery can tell it is still written.

Run on its own: ``cav-record --ros-args -p output:=bags/run1 [-p markers:=false]``.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Bool

from msgs_schema import topics
from msgs_schema.node_params import (
    NodeParameter,
    check_command_line,
    declare_parameters,
    parameters_help,
)
from msgs_schema.ros_types import LATCHED_QOS, MESSAGE_CLASSES, QOS
from sim_bridge.bags import BagWriter
from sim_bridge.follow import RunWatch, follow_run

PARAMETERS = (
    NodeParameter("output", "bags/run", "the bag folder to create (refused if it exists)"),
    NodeParameter("bridge_timeout_s", topics.BRIDGE_TIMEOUT_S,
                  "stop once the bridge has been silent this long, in seconds"),
    NodeParameter("autostart", True, "configure and activate on its own (false: a launcher "
                  "drives the lifecycle, as cav-launch does)"),
    NodeParameter("markers", True, "also record what a viewer draws (road, vehicle markers, "
                  "poses, metrics); false: the contract topics only, lean training bags"),
)
"""The recorder's ROS parameters (declared from this table; ``cav-record --help`` lists it)."""


class RecorderNode(LifecycleNode):
    """Managed: ``configure`` opens the bag and subscribes, ``activate`` announces readiness."""

    def __init__(self) -> None:
        super().__init__("recorder")
        values = declare_parameters(self, PARAMETERS)
        self.output = Path(str(values["output"]))
        self.bridge_timeout_s = float(values["bridge_timeout_s"])
        self.autostart = bool(values["autostart"])
        self.markers = bool(values["markers"])
        """Record what a viewer draws too (road, vehicle markers, poses, metrics); off for lean
        training bags (training reads the contract topics only)."""
        self.specs = topics.contract_topics() + (topics.viz_topics() if self.markers else ())
        self.bag: BagWriter | None = None
        self.watch = RunWatch(self, self.bridge_timeout_s)
        self.subs: list[Any] = []
        self.ready_pub = self.create_publisher(Bool, topics.RECORDER_READY_TOPIC, LATCHED_QOS)
        self.active = False
        self.ready = False

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.output.exists():
            self.get_logger().error(
                f"configure failed: {self.output} exists already; bags are never overwritten"
            )
            return TransitionCallbackReturn.FAILURE
        try:
            self.bag = BagWriter(self.output, self.specs, lock=True)
        except OSError as exc:
            self.get_logger().error(f"configure failed: cannot create {self.output}: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.subs = [
            self.create_subscription(
                MESSAGE_CLASSES[spec.msgtype],
                spec.name,
                # cast: mypy cannot infer a lambda with a default argument (python/mypy#15459)
                cast(
                    "Callable[[bytes], None]",
                    lambda data, name=spec.name: self._on_message(name, data),
                ),
                LATCHED_QOS if spec.name in topics.LATCHED_TOPICS else QOS,
                raw=True,
            )
            for spec in self.specs
        ]
        self.get_logger().info(f"recording {len(self.specs)} topics into {self.output}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = True
        return super().on_activate(state)

    def _on_message(self, topic: str, data: bytes) -> None:
        if self.bag is not None:
            self.bag.write(topic, time.time_ns(), data)
        self.watch.saw(topic, data)

    def check_matched(self) -> None:
        if self.autostart and not self.active:
            label = self._state_machine.current_state[1]
            if label == "unconfigured" and (
                self.trigger_configure() != TransitionCallbackReturn.SUCCESS
            ):
                raise RuntimeError(f"could not open {self.output}")
            if self._state_machine.current_state[1] == "inactive":
                self.trigger_activate()
        if self.active and not self.ready and self.subs and all(
            sub.get_publisher_count() > 0 for sub in self.subs
        ):
            self.ready = True
            self.ready_pub.publish(Bool(data=True))
            self.get_logger().info("all contract topics matched")


class StopSignals:
    """SIGINT/SIGTERM handler: the first one asks the recorder to stop (``requested``), none
    raises, so no signal cuts a message's write or the bag's close short; later ones only say
    that the bag is being closed."""

    def __init__(self) -> None:
        self.requested = False
        self.noted = False

    def __call__(self, signum: int, frame: Any) -> None:
        if self.requested and not self.noted:  # os.write: a print could re-enter a print
            os.write(2, b"cav-record: stopping; the bag is being closed (metadata.yaml), "
                        b"further signals are ignored\n")
            self.noted = True
        self.requested = True

    def install(self) -> None:
        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-record``."""
    argv = list(argv if argv is not None else sys.argv)
    early = check_command_line("cav-record", argv, parameters_help(
        "cav-record", (__doc__ or "").split("\n", 1)[0], PARAMETERS,
        "cav-record --ros-args -p output:=bags/run1 -p markers:=false",
    ))
    if early is not None:
        return early
    rclpy.init(args=argv)
    stop = StopSignals()
    stop.install()  # after rclpy.init, which installs handlers of its own
    node = None
    try:
        node = RecorderNode()
        node.watch.stop_requested = lambda: stop.requested
        executor = EventsExecutor()
        executor.add_node(node)
        recorder = node

        def check() -> float:  # until every topic has matched, often; then four times a second
            recorder.check_matched()
            if recorder.bag is not None:  # what came before a quiet spell reaches the disk too
                recorder.bag.flush_if_due()
            return 0.25 if recorder.ready else 0.05

        follow_run(executor, node.watch, check)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stop.requested = True  # from here on every SIGINT/SIGTERM is only noted
        if node is not None and node.bag is not None:
            node.bag.close()
            node.get_logger().info(f"bag closed: {node.bag.count} messages")
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        # The bag is closed: ignore signals outright now (rclpy's shutdown and Python's own
        # finalization put back handlers under which a late signal would kill the process).
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
