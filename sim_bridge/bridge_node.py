"""The SUMO bridge node: the environment as a ROS 2 node (a thin adapter, no scenario logic).

Per state it publishes ``/clock``, every slot's ``odom`` and ``front_gap``, the road side's
junction state (``/intersection/junction``, whenever the environment has one: shield on or the
``v2x`` observation) and the step status, then collects the slots' commands
(:mod:`sim_bridge.commands`) and steps the environment with them; a slot whose command is late
or invalid runs on the safe fallback for that step (with the shield on, an action of its own
mask: :mod:`cav_core.fallback`). Two modes:

- ``lockstep`` (default): steps as soon as every occupied slot has answered, or when
  ``command_deadline_s`` of wall time has passed;
- ``realtime``: steps every ``step_length_s`` of wall time (10 Hz) with whatever has arrived;
  a step whose work overruns its period is a deadline miss.

At start-up it publishes the run's description on the latched ``/intersection/spec`` (the run id,
the :class:`~cav_core.spec.CavSpec` every CAV must share, the configuration) and listens on the
same topic: a description with another run id means a second stack on this ROS domain, and the
bridge stops with an error instead of mixing the two runs' messages. Before the first step it
waits until every CAV node (and the recorder, if expected) has matched its topics (in the
``v2x`` observation mode every node reads every slot's odometry and the junction state), on the
bridge's side and, from each node's report on ``/stack/cav_wiring``
(:mod:`msgs_schema.wiring`), on the node's side too, so no message of the run is lost, and,
with ``wait_for_start``, until the launcher has published this run's id on ``/stack/start``
(every managed node is active). It says on stderr at once what it waits for (``waiting for 8 CAV
node(s) on ROS_DOMAIN_ID=D ...``) and, every ``wait_report_s`` (10 s), what is still missing.
Progress and episode records go to stdout as JSON lines (read by ``cav-launch``); the run's
records are written to ``results_path`` after every episode (``complete`` false until the last
one, ``interrupted`` true after Ctrl-C),
so a run that stops early keeps the results of its finished episodes.

It spins rclpy's ``EventsExecutor`` (as the CAV nodes and the recorder do): the default
executor rebuilds its wait set on every spin, which in the lockstep loop cost more than the
messages themselves.

Run on its own: ``cav-bridge --ros-args -p episodes:=2 -p seed:=0 -p density:=150.0``.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped, PoseStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range
from std_msgs.msg import Bool, String
from visualization_msgs.msg import MarkerArray

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_core.spec import CavSpec, RunDescription, SpecError
from msgs_schema import topics
from msgs_schema.codec import (
    OdomReading,
    StepStatus,
    VehicleMarkers,
    encode_clock,
    encode_front_gap,
    encode_metrics,
    encode_odometry,
    encode_pose,
    encode_road_markers,
    encode_step_status,
)
from msgs_schema.junction import ROAD_SIDE_ID, junction_values
from msgs_schema.node_params import (
    NodeParameter,
    check_command_line,
    declare_parameters,
    parameters_help,
)
from msgs_schema.ros_types import LATCHED_QOS, QOS, WIRING_READER_QOS
from msgs_schema.wiring import NodeWiring, unwired_slots
from sim_bridge.commands import CommandCollector
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from sim_bridge.metrics import mean_or_nan
from sim_bridge.scene import road_geometry, vehicle_boxes

LISTENER_REFRESH_S = 0.5
"""How often the bridge asks the graph who listens to its optional topics."""
SNAPSHOT_STEP = 60
"""Step of the first episode whose vehicle positions are kept for the top-down picture."""


PARAMETERS = (
    NodeParameter("episodes", 1, "episodes to run"),
    NodeParameter("seed", 0, "seed of the first episode (episode k runs seed + k)"),
    NodeParameter("mode", "lockstep", "lockstep (step once every CAV has answered) or realtime "
                  "(step every step_length_s, 10 Hz)"),
    NodeParameter("command_deadline_s", 1.0, "lockstep: step with the fallback for the slots "
                  "whose command is still missing after this long, in seconds"),
    NodeParameter("expected_cav_nodes", 8, "CAV nodes to wait for before the first step"),
    NodeParameter("expect_recorder", False, "also wait for the recorder "
                  f"({topics.RECORDER_READY_TOPIC}) before the first step"),
    NodeParameter("start_timeout_s", 120.0, "give up if not everything has matched within this "
                  "long, in seconds"),
    NodeParameter("wait_report_s", 10.0, "while waiting to start, say on stderr what is still "
                  "missing every this many seconds"),
    NodeParameter("results_path", "", "write the run's results (JSON) here after every episode "
                  "('': not written)"),
    NodeParameter("sumo_output_dir", "", "write SUMO's tripinfo, collisions and summary XML into "
                  "this folder ('': none)"),
    NodeParameter("progress_every", 20, "a progress line (JSON, stdout) every this many steps"),
    NodeParameter("cav_driver", "policy", "who drives the slot vehicles: policy (the CAV nodes) "
                  "or sumo (SUMO's drivers; the nodes send the no-op)"),
    NodeParameter("density", DEFAULT_DENSITY_VEH_H_LANE,
                  "traffic demand, vehicles per hour and lane"),
    NodeParameter("config_json", "{}", "overrides of the environment's configuration "
                  "(sim_bridge/config.py), a JSON object"),
    NodeParameter("run_id", "", "this run's id ('': a new random one)"),
    NodeParameter("spec_json", "", "the CAV spec (JSON) the scenario must equal ('': not "
                  "checked)"),
    NodeParameter("wait_for_start", False, "also wait for this run's id on "
                  f"{topics.START_TOPIC} (the launcher's start) before the first step"),
)
"""The bridge's ROS parameters (declared from this table; ``cav-bridge --help`` lists it)."""


class ForeignRunError(RuntimeError):
    """Another stack's bridge publishes on this ROS domain."""


def new_run_id() -> str:
    """A run id unique enough to tell two stacks on one machine apart."""
    return uuid.uuid4().hex[:12]


def emit(event: str, **fields: Any) -> None:
    """One JSON line on stdout for the launcher."""
    print(json.dumps({"event": event, **fields}, allow_nan=False), flush=True)


def say(text: str) -> None:
    """One line for the person watching, on stderr (stdout is the launcher's JSON)."""
    print(f"cav-bridge: {text}", file=sys.stderr, flush=True)


class BridgeNode(Node):
    """Publishes the environment's state, applies the CAV nodes' commands."""

    def __init__(self) -> None:
        super().__init__("sumo_bridge")
        p = declare_parameters(self, PARAMETERS)
        self.episodes = int(p["episodes"])
        self.seed = int(p["seed"])
        self.mode = str(p["mode"])
        self.deadline_s = float(p["command_deadline_s"])
        self.expected_nodes = int(p["expected_cav_nodes"])
        self.expect_recorder = bool(p["expect_recorder"])
        self.start_timeout_s = float(p["start_timeout_s"])
        self.wait_report_s = float(p["wait_report_s"])
        """How often, while waiting to start, the bridge says on stderr what is still missing."""
        self.results_path = str(p["results_path"])
        self.sumo_output = str(p["sumo_output_dir"])
        self.progress_every = int(p["progress_every"])
        cav_driver = str(p["cav_driver"])
        density = float(p["density"])
        overrides = json.loads(str(p["config_json"]))
        self.run_id = str(p["run_id"]) or new_run_id()
        expected_spec = str(p["spec_json"])
        self.wait_for_start = bool(p["wait_for_start"])
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode={self.mode!r} must be lockstep or realtime")
        if self.episodes < 1 or self.seed < 0 or self.deadline_s <= 0:
            raise ValueError(
                f"episodes={self.episodes} must be >= 1, seed={self.seed} >= 0 and "
                f"command_deadline_s={self.deadline_s} > 0"
            )
        config = EnvConfig.from_kwargs(density=density, cav_driver=cav_driver, **overrides)
        self.env = IntersectionEnv(
            config, sumo_output_dir=Path(self.sumo_output) if self.sumo_output else None
        )
        if expected_spec:
            self.env.spec.require_equal(
                CavSpec.from_json(expected_spec, "spec_json"), "the bridge's scenario",
                "the launcher's spec",
            )
        self.description = RunDescription(self.run_id, self.env.spec, config.as_dict())
        self.n = self.env.n_agents
        self.dt = config.step_length_s
        self.collector = CommandCollector(self.n)
        self.clock_pub = self.create_publisher(Clock, topics.CLOCK_TOPIC, QOS)
        self.step_pub = self.create_publisher(DiagnosticArray, topics.STEP_TOPIC, QOS)
        self.junction_pub = self.create_publisher(DiagnosticArray, topics.JUNCTION_TOPIC, QOS)
        self.v2x = self.env.spec.obs_mode == "v2x"
        """The CAV nodes observe V2X: each subscribes to every slot's odometry and the junction."""
        self.reads_peers = self.env.spec.obs_mode in ("v2x", "v2v")
        """Each CAV node subscribes to every slot's odometry (V2V: v2x and v2v)."""
        self.junction_readers = self.v2x or self.env.spec.shielded
        """Every CAV node reads the junction state: V2I in v2x, the ``deferred`` flag of its slot
        under the shield in paper mode."""
        self._junction_msg = DiagnosticArray()
        self.odom_pubs = [
            self.create_publisher(Odometry, topics.odom_topic(i), QOS)
            for i in range(self.n)
        ]
        self.gap_pubs = [
            self.create_publisher(Range, topics.front_gap_topic(i), QOS)
            for i in range(self.n)
        ]
        self.cmd_subs = [
            self.create_subscription(
                AccelStamped,
                topics.cmd_topic(i),
                # cast: mypy cannot infer a lambda with a default argument (python/mypy#15459)
                cast(
                    "Callable[[AccelStamped], None]",
                    lambda msg, slot=i: self.collector.offer(slot, msg),
                ),
                QOS,
            )
            for i in range(self.n)
        ]
        # What a viewer draws (built only while somebody listens; the road once, latched).
        self.road_pub = self.create_publisher(MarkerArray, topics.ROAD_TOPIC, LATCHED_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, topics.MARKERS_TOPIC, QOS)
        self.metrics_pub = self.create_publisher(Vector3Stamped, topics.METRICS_TOPIC, QOS)
        self.pose_pubs = [
            self.create_publisher(PoseStamped, topics.pose_topic(i), QOS) for i in range(self.n)
        ]
        self._vehicle_markers = VehicleMarkers()
        self._listeners: dict[int, int] = {}
        self._listeners_until = 0.0
        self._pose_msgs = [PoseStamped() for _ in range(self.n)]
        self._metrics_msg = Vector3Stamped()
        self.road_pub.publish(encode_road_markers(road_geometry(self.env.files.net), 0))
        self._odom_msgs = [Odometry() for _ in range(self.n)]
        self._gap_msgs = [Range() for _ in range(self.n)]
        self.recorder_ready = False
        self.create_subscription(
            Bool, topics.RECORDER_READY_TOPIC, self._on_recorder_ready, LATCHED_QOS
        )
        self.wiring: dict[int, NodeWiring] = {}
        """Per slot, its CAV node's latest report of its own side of the matching."""
        self.create_subscription(
            String, topics.CAV_WIRING_TOPIC, self._on_wiring, WIRING_READER_QOS
        )
        self.foreign: str | None = None
        """The run id of another stack seen on this domain (the run stops)."""
        self.started = not self.wait_for_start
        self.spec_pub = self.create_publisher(String, topics.SPEC_TOPIC, LATCHED_QOS)
        self.create_subscription(String, topics.SPEC_TOPIC, self._on_spec, LATCHED_QOS)
        self.create_subscription(String, topics.START_TOPIC, self._on_start, LATCHED_QOS)
        self.spec_pub.publish(String(data=self.description.to_json()))
        self.executor_ = EventsExecutor()
        self.executor_.add_node(self)
        self.state_index = 0
        self.deadline_misses = 0
        self.step_latencies_s: list[float] = []
        """Wall time of each step: collecting commands, stepping SUMO, publishing the state."""
        self.round_trips_s: list[float] = []
        """Decision round trip of each step: state published -> every command in (lockstep)."""
        self.phase_s = {"collect": 0.0, "env_step": 0.0, "publish": 0.0}
        self.records: list[dict[str, Any]] = []
        self.snapshot: list[dict[str, Any]] = []

    def _on_recorder_ready(self, msg: Bool) -> None:
        self.recorder_ready = bool(msg.data)

    def _on_wiring(self, msg: String) -> None:
        try:
            report = NodeWiring.from_json(msg.data)
        except ValueError as exc:
            say(f"ignoring a malformed report on {topics.CAV_WIRING_TOPIC}: {exc}")
            return
        if report.run_id == self.run_id:  # another run's node is the foreign-run check's job
            self.wiring[report.slot] = report

    def _on_spec(self, msg: String) -> None:
        run_id = RunDescription.run_id_of(msg.data)
        if run_id != self.run_id:
            self.foreign = run_id

    def _on_start(self, msg: String) -> None:
        if msg.data == self.run_id:
            self.started = True

    def spin_once(self, timeout_s: float) -> None:
        """One round of callbacks; raises :class:`ForeignRunError` once another stack shows."""
        self.executor_.spin_once(timeout_sec=timeout_s)
        if self.foreign is not None:
            domain = os.environ.get("ROS_DOMAIN_ID", "0")
            raise ForeignRunError(
                f"another stack (run {self.foreign}) is on ROS_DOMAIN_ID={domain}, where this "
                f"bridge runs run {self.run_id}: the two runs would mix their messages; stopping "
                "(give each stack a domain id of its own)"
            )

    # ------------------------------------------------------------------ start-up
    def _missing_on_nodes(self) -> list[str]:
        """What the CAV nodes' own reports still lack (empty: every node's side has matched)."""
        wanted = 1 + (1 if self.expect_recorder else 0)  # the bridge, and the recorder
        slots = unwired_slots(self.wiring, self.expected_nodes, wanted)
        if not slots:
            return []
        return [f"the node side of {len(slots)} of {self.expected_nodes} CAV node(s) (slot(s) "
                f"{', '.join(map(str, slots))}: no report on {topics.CAV_WIRING_TOPIC} yet, or "
                f"its subscriptions or fewer than {wanted} reader(s) of its commands unmatched)"]

    def _missing(self) -> list[str]:
        """What the first step still waits for on the bridge's own side and from the launcher
        (empty: all there), in words."""
        missing: list[str] = []
        if not self.started:
            missing.append("the launcher's start (/stack/start with this run's id)")
        n = self.expected_nodes
        extra = 1 if self.expect_recorder else 0
        if self.expect_recorder and not self.recorder_ready:
            missing.append(f"the recorder ({topics.RECORDER_READY_TOPIC})")
        nodes, short = [], []
        for i in range(self.n):
            if i < n and self.cmd_subs[i].get_publisher_count() < 1:
                nodes.append(i)
            want = (1 if i < n else 0) + extra
            # A V2X or V2V node reads every slot's odometry, its own slot's front gap only.
            odom_want = n + extra if self.reads_peers else want
            if (got := self.odom_pubs[i].get_subscription_count()) < odom_want:
                short.append(f"{topics.odom_topic(i)} ({got} of {odom_want})")
            if (got := self.gap_pubs[i].get_subscription_count()) < want:
                short.append(f"{topics.front_gap_topic(i)} ({got} of {want})")
        if nodes:
            missing.append(f"{len(nodes)} of {n} CAV node(s) (no command publisher for slot(s) "
                           f"{', '.join(map(str, nodes))})")
        junction_want = (n if self.junction_readers else 0) + extra
        for publisher, topic, want in (
            (self.step_pub, topics.STEP_TOPIC, extra),
            (self.junction_pub, topics.JUNCTION_TOPIC, junction_want),
            (self.clock_pub, topics.CLOCK_TOPIC, extra),
        ):
            if (got := publisher.get_subscription_count()) < want:
                short.append(f"{topic} ({got} of {want})")
        if short:
            more = f" and {len(short) - 4} more topic(s)" if len(short) > 4 else ""
            missing.append("subscribers of " + ", ".join(short[:4]) + more)
        return missing

    def _waiting_for(self) -> str:
        """What the bridge waits for before its first step, said once at start."""
        domain = os.environ.get("ROS_DOMAIN_ID", "0")
        what = f"{self.expected_nodes} CAV node(s)"
        if self.expect_recorder:
            what += " and the recorder"
        if self.wait_for_start:
            what += " and the launcher's start"
        return (f"waiting for {what} on ROS_DOMAIN_ID={domain} (up to "
                f"{self.start_timeout_s:g} s) before the first step")

    def wait_for_matching(self) -> None:
        start = time.monotonic()
        say(self._waiting_for())
        next_report = start + self.wait_report_s
        own_side_at: float | None = None  # when the bridge's own side was first complete
        while True:
            own = self._missing()
            now = time.monotonic()
            if not own and own_side_at is None:
                own_side_at = now
            missing = own + self._missing_on_nodes()
            if not missing:
                break
            if now - start > self.start_timeout_s:
                raise TimeoutError(
                    f"not every CAV node / recorder matched (or no start from the launcher) "
                    f"within {self.start_timeout_s:.0f} s; still missing: {'; '.join(missing)}"
                )
            if now >= next_report:
                say(f"still waiting after {now - start:.0f} s for: {'; '.join(missing)}")
                next_report = now + self.wait_report_s
            self.spin_once(0.05)
        done = time.monotonic()
        own_side_at = done if own_side_at is None else own_side_at
        # How long the nodes' sides lagged the bridge's: the window in which a message could
        # have been lost had the bridge trusted its own half.
        emit("matched", after_s=round(done - start, 3),
             node_side_lag_s=round(done - own_side_at, 3))
        self._listeners_until = 0.0  # count the subscribers anew for the first state

    # ------------------------------------------------------------------ publishing
    def _listened(self, publisher: Any) -> bool:
        """Whether ``publisher`` has a subscriber, from counts refreshed at most every
        :data:`LISTENER_REFRESH_S` (a graph query per optional topic and state would cost the
        lockstep loop more than publishing them; subscribers matched before the first step, as
        the recorder's are, are counted from the first state on)."""
        now = time.monotonic()
        if now >= self._listeners_until:
            self._listeners.clear()
            self._listeners_until = now + LISTENER_REFRESH_S
        count = self._listeners.get(id(publisher))
        if count is None:
            count = self._listeners[id(publisher)] = publisher.get_subscription_count()
        return count > 0

    def _publish_state(
        self, step: int, reward: float, info: dict[str, Any], run_done: bool, applied: list[int]
    ) -> None:
        env = self.env
        stamp = topics.step_stamp_ns(self.state_index, self.dt)
        masks = env.get_avail_actions()
        run_ids = tuple(
            topics.run_vehicle_id(vid, self.episode) if vid is not None else None
            for vid in env.holders
        )
        terminal = bool(info.get("terminated", False) or info.get("truncated", False))
        self.collector.begin(stamp, run_ids, masks, expect_commands=not terminal)
        fallback = set(info.get("fallback_slots", ()))
        status = StepStatus(
            stamp_ns=stamp,
            episode=self.episode,
            seed=self.episode_seed,
            step=step,
            reward=reward,
            collisions=int(info.get("collisions", 0)),
            terminated=bool(info.get("terminated", False)),
            truncated=bool(info.get("truncated", False)),
            run_done=run_done,
            vehicles=tuple(env.holders),
            applied=tuple(applied),
            fallback=tuple(slot in fallback for slot in range(self.n)),
            late_commands=self.collector.late_commands,
            invalid_commands=self.collector.invalid_commands,
            fallback_steps=self.collector.fallback_steps,
        )
        readings = []
        for slot, vid in enumerate(run_ids):
            own = env.readings[slot]
            if vid is None or own is None:
                reading = OdomReading(stamp, None)
                gap = float("inf")
            else:  # the environment's own reading of the slot, with the run's stamp and id
                reading = OdomReading(stamp, vid, own.x_m, own.y_m, own.qz, own.qw, own.speed_mps)
                gap = env.obstacle_gaps_m[slot]
            readings.append(reading)
            self.gap_pubs[slot].publish(encode_front_gap(stamp, vid, gap, self._gap_msgs[slot]))
            self.odom_pubs[slot].publish(encode_odometry(reading, self._odom_msgs[slot]))
        if env.junction is not None and (
            self.junction_readers or self._listened(self.junction_pub)
        ):
            occupied = [vid is not None for vid in run_ids]
            values = junction_values(occupied, env.junction, env.deferred_slots())
            self.junction_pub.publish(encode_junction(stamp, values, self._junction_msg))
        # The slots' inputs go first: the CAV nodes wait for them, only the recorder (or a
        # monitor, a viewer) for these, which are not even built when nobody listens.
        for slot, reading in enumerate(readings):
            if reading.vehicle_id is not None and self._listened(self.pose_pubs[slot]):
                self.pose_pubs[slot].publish(encode_pose(reading, self._pose_msgs[slot]))
        if self._listened(self.markers_pub):
            boxes = vehicle_boxes(env, self.episode, fallback)
            self.markers_pub.publish(self._vehicle_markers.encode(stamp, boxes))
        if self._listened(self.metrics_pub):  # the state's own, the reset's too
            speeds, fuel = list(env.sumo.speeds()), list(env.sumo.fuel_rates())
            self.metrics_pub.publish(encode_metrics(
                stamp, mean_or_nan(speeds), mean_or_nan(fuel), len(speeds), self._metrics_msg))
        if self._listened(self.step_pub):
            self.step_pub.publish(encode_step_status(status))
        if self._listened(self.clock_pub):
            self.clock_pub.publish(encode_clock(stamp))

    # ------------------------------------------------------------------ the run
    def run(self) -> None:
        self.wait_for_matching()
        for k in range(self.episodes):
            self.episode = k
            self.episode_seed = self.seed + k
            self._run_episode(last=k == self.episodes - 1)
            self.write_results(complete=k == self.episodes - 1)
        # Let the last state reach every subscriber (nodes exit on its run_done) before leaving.
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            self.executor_.spin_once(timeout_sec=0.05)
        emit("done", episodes=len(self.records))

    def summary(self, complete: bool, interrupted: bool = False) -> dict[str, Any]:
        """The run's results so far: the finished episodes' records and the run's counters."""
        return {
            "run_id": self.run_id,
            "complete": complete,
            "interrupted": interrupted,
            "episodes": self.records,
            "late_commands": self.collector.late_commands,
            "invalid_commands": self.collector.invalid_commands,
            "fallback_steps": self.collector.fallback_steps,
            "rejections": dict(self.collector.rejections),
            "deadline_misses": self.deadline_misses,
            "mode": self.mode,
            "steps": len(self.step_latencies_s),
            "step_wall_s": self.step_latencies_s,
            "round_trip_s": self.round_trips_s,
            "phase_s": self.phase_s,
            "snapshot": self.snapshot,
            "snapshot_time_s": SNAPSHOT_STEP * self.dt,
            "config": self.env.config.as_dict(),
            "spec": self.env.spec.as_dict(),
        }

    def write_results(self, complete: bool, interrupted: bool = False) -> None:
        """Write :meth:`summary` to ``results_path`` atomically (a reader never sees half)."""
        if not self.results_path:
            return
        path = Path(self.results_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.summary(complete, interrupted), allow_nan=False))
        tmp.replace(path)

    def _run_episode(self, last: bool) -> None:
        env = self.env
        if self.episode > 0:
            self.state_index += 1  # the reset state gets a stamp of its own
        env.reset(seed=self.episode_seed)
        before = (0, 0, 0)
        # A policy-driven warm-up's states have negative step indices (the CAV nodes drive them;
        # the bag decoder starts every episode at step 0, and nothing before it is scored).
        self._publish_state(env.step_index, 0.0, {}, False, [-1] * self.n)
        done = False
        next_tick = time.monotonic() + self.dt
        while not done:
            if env.step_index == 0:  # the episode's own counts start at step 0, after a warm-up
                before = (self.collector.late_commands, self.collector.invalid_commands,
                          self.collector.fallback_steps)
            started = time.monotonic()
            acting = tuple(env.holders)
            collected = self._collect(next_tick)
            waited = time.monotonic()
            commands = self.collector.finish()
            reward, terminated, info = env.step(commands.actions, commands.fallback_slots)
            stepped = time.monotonic()
            step = env.step_index
            self.state_index += 1
            done = terminated or info["truncated"]
            info["terminated"] = terminated
            applied = [
                -1 if (vid is None or slot in commands.fallback_slots) else commands.actions[slot]
                for slot, vid in enumerate(acting)
            ]
            if self.episode == 0 and step == SNAPSHOT_STEP:
                self.snapshot = self._snapshot()
            self._publish_state(step, reward, info, last and done, applied)
            finished = time.monotonic()
            self.step_latencies_s.append(finished - started)
            self.round_trips_s.append(collected - started)
            self.phase_s["collect"] += waited - started
            self.phase_s["env_step"] += stepped - waited
            self.phase_s["publish"] += finished - stepped
            if self.mode == "realtime":
                if finished > next_tick + self.dt:
                    self.deadline_misses += 1
                next_tick += self.dt
            if step > 0 and (step % self.progress_every == 0 or done):
                emit("progress", episode=self.episode, step=step,
                     mean_speed=_finite(env.metrics.speed_series[-1]),
                     collisions=env.metrics.collisions)
        record = {"seed": self.episode_seed, **info["episode"]}
        record["late_commands"] = self.collector.late_commands - before[0]
        record["invalid_commands"] = self.collector.invalid_commands - before[1]
        record["fallback_steps"] = self.collector.fallback_steps - before[2]
        record["speed_series"] = [_finite(v) for v in env.metrics.speed_series]
        record["fuel_series"] = [_finite(v) for v in env.metrics.fuel_series]
        self.records.append(record)
        emit("episode", record={k: v for k, v in record.items() if not k.endswith("_series")})

    def _collect(self, next_tick: float) -> float:
        """Spin until every occupied slot has answered (lockstep) or the deadline passes; in
        real time, until the next tick. Returns when the last command came in (or the end of
        the wait if some never did): the decision round trip ends there."""
        if self.mode == "lockstep":
            deadline = time.monotonic() + self.deadline_s
            while not self.collector.complete() and time.monotonic() < deadline:
                self.spin_once(min(0.01, self.deadline_s))
            return time.monotonic()
        complete_at = None
        while (remaining := next_tick - time.monotonic()) > 0:
            self.spin_once(remaining)
            if complete_at is None and self.collector.complete():
                complete_at = time.monotonic()
        return complete_at if complete_at is not None else time.monotonic()

    def _snapshot(self) -> list[dict[str, Any]]:
        holders = set(self.env.holders)
        return [
            {"id": vid, "cav": vid in holders, **self.env.sumo.pose(vid)}
            for vid in self.env.vehicle_ids
        ]


def encode_junction(
    stamp_ns: int, values: list[tuple[str, str]], msg: DiagnosticArray | None = None
) -> DiagnosticArray:
    """The ``/intersection/junction`` message of one state from the pairs of
    :func:`msgs_schema.junction.junction_values`; fills ``msg`` (one per bridge, reused) if
    given."""
    msg = DiagnosticArray() if msg is None else msg
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = topics.JUNCTION_FRAME
    if len(msg.status) != 1 or len(msg.status[0].values) != len(values):
        msg.status = [DiagnosticStatus(level=DiagnosticStatus.OK,
                                       name=topics.JUNCTION_STATUS_NAME,
                                       hardware_id=ROAD_SIDE_ID)]
        msg.status[0].values = [KeyValue(key=k, value=v) for k, v in values]
        return msg
    for entry, (key, value) in zip(msg.status[0].values, values, strict=True):
        entry.key = key
        entry.value = value
    return msg


def _finite(value: float) -> float | None:
    return None if value != value else value


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-bridge``."""
    argv = list(argv if argv is not None else sys.argv)
    early = check_command_line("cav-bridge", argv, parameters_help(
        "cav-bridge", (__doc__ or "").split("\n", 1)[0], PARAMETERS,
        "cav-bridge --ros-args -p episodes:=2 -p seed:=0 -p density:=150.0",
    ))
    if early is not None:
        return early
    rclpy.init(args=argv)
    node = None
    code = 0
    try:
        node = BridgeNode()
        node.run()
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130
        # The launcher may signal twice (at Ctrl-C, then when it stops the run): a second
        # interrupt must not cut the results short while they are written.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if node is not None and node.records:
            node.write_results(complete=False, interrupted=True)
    except (ForeignRunError, SpecError, TimeoutError) as exc:  # a clear message, no traceback
        emit("error", message=str(exc))
        print(f"cav-bridge: {exc}", file=sys.stderr, flush=True)
        code = 1
        if node is not None and node.records:
            node.write_results(complete=False)
    except Exception as exc:  # report and exit non-zero: the launcher watches the code
        emit("error", message=f"{type(exc).__name__}: {exc}")
        traceback.print_exc()
        code = 1
    finally:
        if node is not None:
            node.env.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
