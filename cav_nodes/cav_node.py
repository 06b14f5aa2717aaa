"""One CAV node per agent slot, each in its own OS process: decentralised action selection.

A managed (lifecycle) node, like the nodes ``launch_ros`` and nav2's lifecycle manager drive:

- *unconfigured*: subscribed to the latched ``/intersection/spec`` and to what its observation
  mode needs (below); it does nothing with them yet;
- ``configure``: takes the scenario's :class:`~cav_core.spec.CavSpec` (the ``spec_json``
  parameter, or the bridge's spec topic if none is given), builds the policy and checks a
  checkpoint's spec against it. It fails, logging ``configure failed: <reason>`` (the launcher
  reports that line), on a bad checkpoint or a spec that does not match;
- ``activate``: starts publishing commands.

In every state it reports its own side of the start-up matching on the latched
``/stack/cav_wiring`` (:mod:`msgs_schema.wiring`: how many readers its command publisher has
matched, whether each input subscription has matched a publisher), whenever that changes; the
bridge takes its first step only once every node's report is complete, because DDS matches each
side on its own and a command sent before its publisher has matched the bridge is lost.

What it subscribes to follows the spec's observation mode (``spec.obs_mode``): ``paper``, its
slot's ``odom`` and ``front_gap``, and under the shield the road side's ``/intersection/junction``
for one flag (whether SUMO still drives its vehicle: then only the no-op is available, as in the
environment); ``v2x``, also the other 7 slots' ``odom`` and the whole junction state. (With no
``spec_json`` the mode is known once the bridge's spec has arrived: the subscriptions are made
then, before ``configure`` can succeed.) Messages are kept by stamp; while active it acts on a
state once every message of that stamp it needs has arrived (stamps older than the last one it
acted on are dropped, and at most 16 are kept): one call of :func:`cav_core.v2x.observe_agent`
turns them into the observation and the mask (the function the bag reader calls; the same
arithmetic as the environment's; in both modes a slot the junction state reports ``deferred``,
still driven by SUMO, gets the no-op alone), the policy picks an action (keeping the GRU hidden
state of the vehicle it drives, reset when the vehicle changes) and the node publishes the stamped
command. A new episode shows in the vehicle id (``<SUMO id>/<episode>``): the policy is then reset
with the episode's seed ``seed + episode``.

The spec the bridge publishes is checked against the node's: a different spec makes the node stop
acting and exit with code 3; a description with another ``run_id`` than the node's (a second stack
on the same ROS domain) makes it exit with code 4. Bad parameters exit with code 2. The node
exits 0 when the bridge has gone (left the graph, or silent for ``bridge_timeout_s``).

Parameters (``--ros-args -p name:=value``): ``slot`` (0..7), ``policy`` (one of
:data:`cav_nodes.policies.POLICIES` or a checkpoint folder: ``sumo``, ``signal`` and
``overpass-sumo``, where SUMO drives and the node sends the no-op; ``overpass``, the limit, the
``accelerate`` rule at the conflict-free junction; ``random``, ``keep``, ``accelerate``,
``untrained``, ``default``; a reference's junction type and driver are the run's configuration,
which ``cav-launch`` sets from the policy), ``epsilon`` (exploration, network policies), ``sample``
(network policies draw from the masked softmax of their outputs, a PPO actor's stochastic policy,
instead of the argmax), ``network_seed``, ``seed`` (the run's first episode seed), ``spec_json``
(empty: take the bridge's), ``run_id`` (empty: accept the first run seen), ``bridge_timeout_s`` and
``autostart`` (configure and activate on its own once it has a spec: the default when run alone;
``cav-launch`` passes ``false`` and drives the transitions itself), and the fault injector's
``impair_delay_ms``, ``impair_loss`` and ``impair_seed`` (off by default:
:mod:`cav_core.impairment`; on, every state message the node receives and every command it sends
crosses a seeded link that delays and loses them, and the node logs the link's counts as one
``impairment {json}`` line at exit, which ``cav-launch`` puts in the run's results).

It spins rclpy's ``EventsExecutor``, as the bridge does: with ten processes on two cores, the
default executor's bookkeeping on every spin held the lockstep loop to about half the rate of the
raw rclpy echo baseline (``cav-bench ros``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from typing import cast

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.subscription import Subscription
from sensor_msgs.msg import Range
from std_msgs.msg import String

from cav_core.impairment import INBOUND, OUTBOUND, ImpairedLink, Impairment
from cav_core.spec import CavSpec, RunDescription, SpecError
from cav_core.v2x import observe_agent
from cav_nodes.policies import POLICIES, AgentPolicy, make_agent_policy
from msgs_schema import topics
from msgs_schema.codec import decode_front_gap, decode_odometry, encode_command
from msgs_schema.junction import JunctionReport, decode_junction
from msgs_schema.node_params import (
    NodeParameter,
    check_command_line,
    declare_parameters,
    parameters_help,
)
from msgs_schema.records import OdomReading, from_time
from msgs_schema.ros_types import LATCHED_QOS, QOS
from msgs_schema.wiring import NodeWiring

_KEEP_STATES = 16
"""States (stamps) kept while some of their messages are missing (older ones are dropped)."""
WIRING_PERIOD_S = 0.05
"""How often a node checks its side of the matching before the run's first state (after it,
twice a second)."""
_GAP = "gap"
_JUNCTION = "junction"
EXIT_BAD_PARAMETERS = 2
EXIT_SPEC_MISMATCH = 3
EXIT_FOREIGN_RUN = 4
WAITING_LOG_PERIOD_S = 5.0
"""How often a node with no bridge in sight says so."""

PARAMETERS = (
    NodeParameter("slot", 0, f"the agent slot this node drives, 0..{topics.N_SLOTS - 1} (the "
                  "node is named cav_<slot>)"),
    NodeParameter("policy", "keep", f"one of {', '.join(POLICIES)}, or a checkpoint folder"),
    NodeParameter("epsilon", 0.0, "exploration of network policies, in [0, 1]",
                  dynamic_typing=True),
    NodeParameter("sample", False, "network policies draw from the masked softmax of their "
                  "outputs instead of taking the argmax"),
    NodeParameter("network_seed", 0, "seed of the untrained network's weights"),
    NodeParameter("seed", 0, "the run's first episode seed (the policy is reset with seed + "
                  "episode)"),
    NodeParameter("spec_json", "", "the scenario's CAV spec, JSON ('': take the bridge's from "
                  f"{topics.SPEC_TOPIC})"),
    NodeParameter("run_id", "", "the run to follow ('': the first one seen)"),
    NodeParameter("bridge_timeout_s", topics.BRIDGE_TIMEOUT_S,
                  "exit once the bridge has been silent this long, in seconds"),
    NodeParameter("autostart", True, "configure and activate on its own once a spec is known "
                  "(false: a launcher drives the lifecycle, as cav-launch does)"),
    NodeParameter("impair_delay_ms", 0.0, "fault injector: mean one-way delay of every message "
                  "in and out, in ms (0: none)", dynamic_typing=True),
    NodeParameter("impair_loss", 0.0, "fault injector: probability that a message in or out "
                  "is lost (0: none)", dynamic_typing=True),
    NodeParameter("impair_seed", 0, "fault injector: seed of its draws"),
)
"""A CAV node's ROS parameters (declared from this table; ``cav-node --help`` lists it)."""


class CavNode(LifecycleNode):
    """Drives whichever vehicle holds one slot."""

    def __init__(self, slot: int) -> None:
        super().__init__(f"cav_{slot}")
        p = declare_parameters(self, PARAMETERS, {"slot": slot})
        self.slot = int(p["slot"])
        if not 0 <= self.slot < topics.N_SLOTS:
            raise ValueError(f"slot={self.slot} is out of range [0, {topics.N_SLOTS})")
        self.policy_name = str(p["policy"])
        self.epsilon = float(p["epsilon"])
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon={self.epsilon} must be in [0, 1]")
        self.sample = bool(p["sample"])
        self.network_seed = int(p["network_seed"])
        self.run_seed = int(p["seed"])
        spec_json = str(p["spec_json"])
        self.run_id = str(p["run_id"])
        self.bridge_timeout_s = float(p["bridge_timeout_s"])
        self.autostart = bool(p["autostart"])
        self.impairment = Impairment(
            float(p["impair_delay_ms"]), float(p["impair_loss"]), int(p["impair_seed"])
        )
        self.links: tuple[ImpairedLink, ImpairedLink] | None = (
            (ImpairedLink(self.impairment, self.slot, INBOUND),
             ImpairedLink(self.impairment, self.slot, OUTBOUND))
            if self.impairment.active else None
        )
        """The fault injector's inbound and outbound links (``None``: off)."""
        self.spec: CavSpec | None = CavSpec.from_json(spec_json, "spec_json") if spec_json else None
        self.bridge_run: RunDescription | None = None
        self.fatal: tuple[int, str] | None = None
        """``(exit code, reason)`` once the node must stop (spec mismatch, foreign run)."""
        self.policy: AgentPolicy | None = None
        self.cmd_pub = None
        self.active = False
        self.pending: dict[int, dict[object, object]] = {}
        """Per stamp, the messages of that state received so far: ``slot -> OdomReading``,
        ``"gap" -> float``, ``"junction" -> JunctionReport``."""
        self.needed = 0
        """How many messages a state needs (0: not known until the spec is)."""
        self.last_acted = -1
        self.episode = -1
        self.decisions = 0
        self.last_message: float | None = None
        self.input_subs: list[Subscription] = []
        """The subscriptions the observation needs (their matching is reported)."""
        self.wiring_pub = self.create_publisher(String, topics.CAV_WIRING_TOPIC, LATCHED_QOS)
        self.wiring: NodeWiring | None = None
        """The last wiring report published (``None``: none yet)."""
        self.first_command_out = False
        """The first command has been published (only it can leave before its publisher has
        matched the bridge: the bridge's first step waits for this node's report)."""
        self.create_subscription(String, topics.SPEC_TOPIC, self._on_spec, LATCHED_QOS)
        if self.spec is not None:
            self._subscribe_inputs(self.spec)
        self.get_logger().info(
            f"slot {self.slot}: policy {self.policy_name}, unconfigured "
            f"(ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')})"
        )

    def _subscribe_inputs(self, spec: CavSpec) -> None:
        """Subscribe to the topics the spec's observation mode needs (once)."""
        if self.needed:
            return
        v2x = spec.obs_mode == "v2x"
        # The junction state: V2I for v2x; under the shield also for the paper mode, which reads
        # only whether SUMO still drives this slot's vehicle (then its mask is the no-op alone).
        reads_junction = v2x or spec.shielded
        # Every slot's odometry: V2V, for v2x and v2v.
        odom_slots = range(topics.N_SLOTS) if spec.obs_mode in ("v2x", "v2v") else (self.slot,)
        for j in odom_slots:
            self.input_subs.append(self.create_subscription(
                Odometry, topics.odom_topic(j),
                # cast: mypy cannot infer a lambda with a default argument (python/mypy#15459)
                cast("Callable[[Odometry], None]", lambda msg, j=j: self._on_odom(j, msg)), QOS,
            ))
        self.input_subs.append(
            self.create_subscription(Range, topics.front_gap_topic(self.slot), self._on_gap, QOS)
        )
        if reads_junction:
            self.input_subs.append(self.create_subscription(
                DiagnosticArray, topics.JUNCTION_TOPIC, self._on_junction, QOS
            ))
        self.needed = len(odom_slots) + 1 + (1 if reads_junction else 0)

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Take the spec, build the policy (a checkpoint is checked against the spec)."""
        spec = self.spec or (self.bridge_run.spec if self.bridge_run is not None else None)
        if spec is None:
            self.get_logger().error(
                f"configure failed: no spec yet (none given and none received on "
                f"{topics.SPEC_TOPIC})"
            )
            return TransitionCallbackReturn.FAILURE
        try:
            self.policy = make_agent_policy(
                self.policy_name, self.slot, self.epsilon, self.network_seed, spec=spec,
                sample=self.sample,
            )
        except (ValueError, OSError) as exc:  # CheckpointError and SpecError are ValueErrors
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.spec = spec
        self.cmd_pub = self.create_lifecycle_publisher(
            AccelStamped, topics.cmd_topic(self.slot), QOS
        )
        self.get_logger().info(f"configured: policy {self.policy.name}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = True
        self.get_logger().info("active")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.cmd_pub is not None:
            self.destroy_lifecycle_publisher(self.cmd_pub)
        self.cmd_pub = None
        self.policy = None
        return TransitionCallbackReturn.SUCCESS

    # ------------------------------------------------------------------ callbacks
    def _on_spec(self, msg: String) -> None:
        try:
            run = RunDescription.from_json(msg.data, topics.SPEC_TOPIC)
        except SpecError as exc:
            self.fatal = (EXIT_SPEC_MISMATCH, f"unreadable run description: {exc}")
            return
        expected = self.run_id or (self.bridge_run.run_id if self.bridge_run else run.run_id)
        if run.run_id != expected:
            self.fatal = (EXIT_FOREIGN_RUN, _foreign(expected, run.run_id))
            return
        self.bridge_run = run
        if self.spec is not None and run.spec != self.spec:
            self.fatal = (
                EXIT_SPEC_MISMATCH,
                "the bridge's spec differs from this node's: "
                f"{'; '.join(self.spec.differences(run.spec))} (this node's != the bridge's); "
                "refusing to act",
            )
            return
        self._subscribe_inputs(run.spec)

    def _on_odom(self, slot: int, msg: Odometry) -> None:
        self._receive(lambda: self._take_odom(slot, msg))

    def _on_gap(self, msg: Range) -> None:
        self._receive(lambda: self._take_gap(msg))

    def _on_junction(self, msg: DiagnosticArray) -> None:
        self._receive(lambda: self._take_junction(msg))

    def _receive(self, deliver: Callable[[], None]) -> None:
        """A state message off the wire: to the node's logic now, or through the injector."""
        now = time.monotonic()
        self.last_message = now  # the link is alive, whatever the injector does with it
        if self.links is None:
            deliver()
        else:
            self.links[INBOUND].offer(deliver, now)

    def _send(self, msg: AccelStamped) -> None:
        """A command to the wire: now, or through the injector."""
        if self.links is None:
            self._publish(msg)
        else:
            self.links[OUTBOUND].offer(msg, time.monotonic())

    def _publish(self, msg: AccelStamped) -> None:
        if self.cmd_pub is not None and self.active:
            if not self.first_command_out:
                self.first_command_out = True
                if self.cmd_pub.get_subscription_count() == 0:
                    # A volatile writer drops what it sends before matching a reader.
                    self.get_logger().warning(
                        f"a command (state {from_time(msg.header.stamp)}) went out before its "
                        f"publisher had matched any reader: it is lost"
                    )
            self.cmd_pub.publish(msg)

    def pump(self, now_s: float) -> float | None:
        """Hand on what the injector's links hold for ``now_s``; when the next is due."""
        if self.links is None:
            return None
        inbound, outbound = self.links
        for deliver in inbound.due(now_s):
            deliver()
        for msg in outbound.due(now_s):
            self._publish(msg)
        times = [t for t in (inbound.next_due_s(), outbound.next_due_s()) if t is not None]
        return min(times) if times else None

    def impairment_report(self) -> dict[str, object]:
        """The injector's settings and each direction's counts."""
        report: dict[str, object] = {"slot": self.slot, **self.impairment.as_dict()}
        if self.links is not None:
            report["inbound"], report["outbound"] = (link.counts() for link in self.links)
        return report

    def _take_odom(self, slot: int, msg: Odometry) -> None:
        reading = decode_odometry(msg)
        self._store(reading.stamp_ns, slot, reading)

    def _take_gap(self, msg: Range) -> None:
        stamp, gap = decode_front_gap(msg)
        self._store(stamp, _GAP, gap)

    def _take_junction(self, msg: DiagnosticArray) -> None:
        report = decode_junction(msg)
        self._store(report.stamp_ns, _JUNCTION, report)

    def _store(self, stamp: int, key: object, value: object) -> None:
        if not self.active or self.fatal is not None or stamp <= self.last_acted:
            return
        state = self.pending.get(stamp)
        if state is None:
            state = self.pending[stamp] = {}
            if len(self.pending) > _KEEP_STATES:
                del self.pending[min(self.pending)]
                if stamp not in self.pending:
                    return
        state[key] = value
        if len(state) == self.needed:
            self._act(stamp)

    def _act(self, stamp: int) -> None:
        if self.spec is None or self.policy is None or self.cmd_pub is None:
            return
        state = self.pending.pop(stamp)
        self.last_acted = stamp
        for old in [s for s in self.pending if s <= stamp]:
            del self.pending[old]
        reading = cast(OdomReading, state[self.slot])
        gap = cast(float, state[_GAP])
        vehicle = reading.vehicle_id
        if vehicle is not None:
            _, episode = topics.parse_run_vehicle_id(vehicle)
            if episode != self.episode:  # first vehicle of a new episode in this slot
                self.episode = episode
                self.policy.reset(self.run_seed + episode)
        readings: list[OdomReading | None] | None = None
        junction: JunctionReport | None = None
        if _JUNCTION in state:
            junction = cast(JunctionReport, state[_JUNCTION])
        if self.spec.obs_mode in ("v2x", "v2v"):  # every slot's odometry
            odometry = [cast(OdomReading, state[j]) for j in range(topics.N_SLOTS)]
            readings = [r if r.vehicle_id is not None else None for r in odometry]
        obs, mask = observe_agent(
            self.spec, self.slot, reading if vehicle is not None else None, gap, readings,
            junction,
        )
        action = self.policy.act(
            np.asarray(obs, dtype=np.float32), np.asarray(mask, dtype=np.int8), vehicle
        )
        if vehicle is not None:
            self._send(encode_command(stamp, vehicle, action))
            self.decisions += 1

    # ------------------------------------------------------------------ lifetime
    def autostart_step(self) -> None:
        """Alone (``autostart``), configure and activate once a spec is known."""
        if not self.autostart or self.active or self.fatal is not None:
            return
        if self.spec is None and self.bridge_run is None:
            return
        label = self.lifecycle_label()
        if label == "unconfigured":
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                self.fatal = (EXIT_BAD_PARAMETERS, "could not configure (see above)")
                return
            label = "inactive"
        if label == "inactive":
            self.trigger_activate()

    def report_wiring(self) -> NodeWiring | None:
        """Publish this slot's side of the matching if it changed since the last report (none
        before the run id is known); returns the current report. Matched counts are local DDS
        queries, cheap enough to ask often while the bridge waits."""
        run_id = self.run_id or (self.bridge_run.run_id if self.bridge_run is not None else "")
        if not run_id:
            return None
        report = NodeWiring.observe(
            run_id, self.slot, self.cmd_pub if self.active else None, self.input_subs
        )
        if report != self.wiring:
            self.wiring_pub.publish(String(data=report.to_json()))
            self.wiring = report
        return report

    def lifecycle_label(self) -> str:
        """The node's lifecycle state (``unconfigured``, ``inactive``, ``active``...)."""
        return str(self._state_machine.current_state[1])

    def bridge_alive(self) -> bool:
        """False once the bridge has published and then either left the graph or been silent
        for ``bridge_timeout_s`` (a killed process stays in DDS discovery for a while, so
        silence is the test that does not wait for its lease to expire)."""
        if self.last_message is None:
            return True
        if self.count_publishers(topics.odom_topic(self.slot)) == 0:
            return False
        return time.monotonic() - self.last_message < self.bridge_timeout_s


def _foreign(mine: str, theirs: str) -> str:
    domain = os.environ.get("ROS_DOMAIN_ID", "0")
    return (
        f"a foreign run ({theirs}) publishes on ROS_DOMAIN_ID={domain}, where this node belongs "
        f"to run {mine}: two stacks on one domain would mix their messages; stopping"
    )


def slot_from_argv(argv: list[str]) -> int:
    """Slot from the command line (``slot:=N``), to name the node before parameters exist;
    ``ValueError`` naming ``slot`` unless it is an int in range."""
    for arg in argv:
        if arg.startswith("slot:="):
            text = arg.split(":=", 1)[1]
            if not text.lstrip("-").isdigit() or not 0 <= int(text) < topics.N_SLOTS:
                raise ValueError(f"slot={text!r} must be an int in [0, {topics.N_SLOTS})")
            return int(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-node``."""
    argv = list(argv if argv is not None else sys.argv)
    early = check_command_line("cav-node", argv, parameters_help(
        "cav-node", (__doc__ or "").split("\n", 1)[0], PARAMETERS,
        "cav-node --ros-args -p slot:=3 -p policy:=default",
    ))
    if early is not None:
        return early
    torch.set_num_threads(1)
    try:
        slot = slot_from_argv(argv)
        rclpy.init(args=argv)
    except Exception as exc:  # malformed --ros-args: rclpy raises RCLError and friends
        print(f"cav-node: bad arguments: {exc}", file=sys.stderr, flush=True)
        return EXIT_BAD_PARAMETERS
    node: CavNode | None = None
    code = 0
    profiler = None
    if os.environ.get("CAV_PROFILE_DIR"):  # developer aid: a cProfile dump per node
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
    try:
        try:
            node = CavNode(slot)
        except Exception as exc:  # a wrong type or value of a parameter: one line, exit 2
            print(f"cav-node: bad parameter: {type(exc).__name__}: {exc}", file=sys.stderr,
                  flush=True)
            return EXIT_BAD_PARAMETERS
        executor = EventsExecutor()
        executor.add_node(node)
        next_check = 0.0
        next_waiting_log = time.monotonic() + WAITING_LOG_PERIOD_S
        next_due: float | None = None
        next_wiring = 0.0
        while rclpy.ok():
            # Until the first state arrives the bridge may be waiting on this node's report.
            idle = 0.5 if node.last_message is not None else WIRING_PERIOD_S
            wait = idle if next_due is None else min(idle, max(0.0, next_due - time.monotonic()))
            executor.spin_once(timeout_sec=wait)
            next_due = node.pump(time.monotonic())
            if node.fatal is not None:
                code, reason = node.fatal
                node.get_logger().error(reason)
                break
            now = time.monotonic()
            if now >= next_wiring:
                node.report_wiring()
                next_wiring = now + (0.5 if node.last_message is not None else WIRING_PERIOD_S)
            if now >= next_check:  # a graph query costs more than a step's work: not every spin
                node.autostart_step()
                if not node.bridge_alive():
                    node.get_logger().info(
                        f"bridge gone: exiting after {node.decisions} decisions"
                    )
                    break
                next_check = now + 0.5
            if node.last_message is None and now >= next_waiting_log:
                node.get_logger().info(
                    f"waiting for a bridge on ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}"
                    f" (nothing on {topics.odom_topic(node.slot)} yet; "
                    f"{'active' if node.active else node.lifecycle_label()})"
                )
                next_waiting_log = now + WAITING_LOG_PERIOD_S
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if profiler is not None and node is not None:
            profiler.disable()
            folder = os.environ["CAV_PROFILE_DIR"]
            profiler.dump_stats(os.path.join(folder, f"cav_{node.slot}.prof"))
        if node is not None:
            if node.links is not None:
                node.get_logger().info(f"impairment {json.dumps(node.impairment_report())}")
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
