"""One CAV node per agent slot, each in its own OS process: decentralised action selection.

The node subscribes to its slot's ``odom`` and ``front_gap`` only (its own inputs) and acts on a
state once it has both messages of that stamp: it builds the observation and the mask with the
shared code (:mod:`sim_bridge.observe`, :mod:`sim_bridge.masks`), asks its policy for an action
(keeping the GRU hidden state of the vehicle it drives, reset when the vehicle changes) and
publishes the stamped command. A new episode shows in the vehicle id (``<SUMO id>/<episode>``):
the policy is then reset with the episode's seed ``seed + episode``. The node exits cleanly when
the bridge has gone (left the graph, or silent for ``bridge_timeout_s``).

Parameters (``--ros-args -p name:=value``): ``slot`` (0..7), ``policy`` (sumo, random, keep,
untrained), ``epsilon`` (exploration, network policies), ``network_seed``, ``seed`` (the run's
first episode seed), and the scenario's ``junction_entry_m``, ``position_scale_m``,
``speed_scale_mps``, ``step_length_s``, ``mask_min_gap_m``, ``stop_margin_m`` (the mask's
stopping rule; negative: off, as with ``safety_shield=false``), plus ``bridge_timeout_s``.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import rclpy
import torch
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Range

from cav_nodes.policies import make_agent_policy
from msgs_schema import topics
from msgs_schema.codec import decode_front_gap, decode_odometry, encode_command
from msgs_schema.observation import ObservationNormalisation
from msgs_schema.ros_types import QOS
from sim_bridge.masks import action_mask
from sim_bridge.observe import EMPTY_OBSERVATION, vehicle_observation

_KEEP_STATES = 16
"""Unmatched messages kept per topic (older stamps are dropped)."""


class CavNode(Node):
    """Drives whichever vehicle holds one slot."""

    def __init__(self) -> None:
        super().__init__(f"cav_{sys_slot()}")
        p = self.declare_parameter
        self.slot = int(p("slot", 0).value)
        policy = str(p("policy", "keep").value)
        epsilon = float(p("epsilon", 0.0).value)
        network_seed = int(p("network_seed", 0).value)
        self.run_seed = int(p("seed", 0).value)
        self.entry_m = float(p("junction_entry_m", 10.4).value)
        self.norm = ObservationNormalisation(
            float(p("position_scale_m", 100.0).value), float(p("speed_scale_mps", 15.0).value)
        )
        self.dt = float(p("step_length_s", 0.1).value)
        self.min_gap = float(p("mask_min_gap_m", 5.0).value)
        stop_margin = float(p("stop_margin_m", 1.0).value)
        self.stop_margin: float | None = stop_margin if stop_margin >= 0.0 else None
        self.bridge_timeout_s = float(p("bridge_timeout_s", 5.0).value)
        self.policy = make_agent_policy(policy, self.slot, epsilon, network_seed)
        self.odom: dict[int, object] = {}
        self.gaps: dict[int, float] = {}
        self.last_acted = -1
        self.episode = -1
        self.decisions = 0
        self.last_message: float | None = None
        self.cmd_pub = self.create_publisher(AccelStamped, topics.cmd_topic(self.slot), QOS)
        self.create_subscription(Odometry, topics.odom_topic(self.slot), self._on_odom, QOS)
        self.create_subscription(Range, topics.front_gap_topic(self.slot), self._on_gap, QOS)
        self.get_logger().info(f"slot {self.slot}: policy {self.policy.name}")

    # ------------------------------------------------------------------ callbacks
    def _on_odom(self, msg: Odometry) -> None:
        reading = decode_odometry(msg)
        self._store(self.odom, reading.stamp_ns, reading)

    def _on_gap(self, msg: Range) -> None:
        stamp, gap = decode_front_gap(msg)
        self._store(self.gaps, stamp, gap)

    def _store(self, cache: dict, stamp: int, value: object) -> None:
        self.last_message = time.monotonic()
        if stamp <= self.last_acted:
            return
        cache[stamp] = value
        if len(cache) > _KEEP_STATES:
            del cache[min(cache)]
        if stamp in self.odom and stamp in self.gaps:
            self._act(stamp)

    def _act(self, stamp: int) -> None:
        reading = self.odom.pop(stamp)
        gap = self.gaps.pop(stamp)
        self.last_acted = stamp
        for cache in (self.odom, self.gaps):
            for old in [s for s in cache if s <= stamp]:
                del cache[old]
        occupied = reading.vehicle_id is not None
        if occupied:
            _, episode = topics.parse_run_vehicle_id(reading.vehicle_id)
            if episode != self.episode:  # first vehicle of a new episode in this slot
                self.episode = episode
                self.policy.reset(self.run_seed + episode)
            obs = np.asarray(
                vehicle_observation(
                    self.slot, reading.x_m, reading.y_m, reading.speed_mps,
                    reading.qz, reading.qw, self.entry_m, self.norm, gap,
                ),
                dtype=np.float32,
            )
        else:
            obs = np.asarray(EMPTY_OBSERVATION, dtype=np.float32)
        mask = action_mask(
            occupied, reading.speed_mps, gap, self.dt, self.norm.speed_scale_mps, self.min_gap,
            self.stop_margin,
        )
        action = self.policy.act(obs, mask, reading.vehicle_id)
        if occupied:
            self.cmd_pub.publish(encode_command(stamp, reading.vehicle_id, action))
            self.decisions += 1

    # ------------------------------------------------------------------ lifetime
    def bridge_alive(self) -> bool:
        """False once the bridge has published and then either left the graph or been silent
        for ``bridge_timeout_s`` (a killed process stays in DDS discovery for a while, so
        silence is the test that does not wait for its lease to expire)."""
        if self.last_message is None:
            return True
        if self.count_publishers(topics.odom_topic(self.slot)) == 0:
            return False
        return time.monotonic() - self.last_message < self.bridge_timeout_s


def sys_slot() -> int:
    """Slot from the command line (``slot:=N``), to name the node before parameters exist."""
    for arg in sys.argv:
        if arg.startswith("slot:="):
            return int(arg.split(":=", 1)[1])
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-node``."""
    torch.set_num_threads(1)
    rclpy.init(args=argv if argv is not None else sys.argv)
    node = None
    profiler = None
    if os.environ.get("CAV_PROFILE_DIR"):  # developer aid: a cProfile dump per node
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
    try:
        node = CavNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        next_check = 0.0
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.5)
            now = time.monotonic()
            if now >= next_check:  # a graph query costs more than a step's work: not every spin
                if not node.bridge_alive():
                    break
                next_check = now + 0.5
        node.get_logger().info(f"bridge gone: exiting after {node.decisions} decisions")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if profiler is not None and node is not None:
            profiler.disable()
            folder = os.environ["CAV_PROFILE_DIR"]
            profiler.dump_stats(os.path.join(folder, f"cav_{node.slot}.prof"))
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
