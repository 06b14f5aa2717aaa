"""The ROS 2 topic contract between the SUMO bridge, the CAV nodes and the recorder.

Standard interfaces only (a custom interface package cannot be built from the available wheels).
Every topic uses :data:`~msgs_schema.ros_types.QOS` (keep-last 100, volatile; reliable unless
the run chose best effort, :data:`QOS_ENV`) except the latched
``/intersection/spec``, ``/stack/start`` and ``/recorder/ready`` (reliable, transient local,
depth 1: a late joiner still gets the last value). Times are ROS time: the bridge
publishes ``/clock`` and stamps every message with it; it advances by one step length (0.1 s) per
published state and never goes back, even across episodes, so a command for an old state can
always be told from one for the current state. Frame ``junction``: x east, y north, metres, origin
at the junction centre.

``/clock`` — ``rosgraph_msgs/Clock``
    ``clock``: ROS time of the state being published.

``/cav_<i>/odom`` — ``nav_msgs/Odometry``, one per agent slot ``i`` (0..7)
    ``header.stamp``: the state's ROS time. ``header.frame_id``: ``junction``.
    ``child_frame_id``: the vehicle holding the slot as ``<SUMO id>/<episode>`` (unique over the
    run: SUMO reuses ids in every episode); empty string for an empty slot (every other field is
    then zero). A CAV node resets its recurrent state when this changes, and seeds its episode's
    random draws from the episode index.
    ``pose.pose.position.x, .y``: front bumper, m. ``pose.pose.orientation``: yaw quaternion of the
    driving direction (``x = y = 0``; ``z, w`` carry the yaw: 0 = east, counter-clockwise).
    ``twist.twist.linear.x``: speed along the driving direction, m/s. Covariances unused (zero).

``/cav_<i>/front_gap`` — ``sensor_msgs/Range``
    ``header``: as the odometry of the same state, ``frame_id`` = the vehicle id (as above).
    ``range``: distance from the vehicle's front bumper to the obstacle ahead, m (float32, the
    input of the action mask): its leader's rear, or, while the road side holds the vehicle, the
    point it must stop short of if that is nearer: its stop line (the box rule,
    :mod:`cav_core.shield`, and a held vehicle under the zone rule, :mod:`cav_core.zones`) or
    the start of a conflict zone still held by another vehicle, which can lie inside the junction
    (a vehicle following under the zone rule). The bridge plays the road-side unit; the CAV cannot
    tell these apart and needs not: its mask keeps it able to stop short of any of them. ``+inf``
    when there is none within ``max_range`` (REP 117). With ``safety_shield=false`` it is the
    leader's rear only.
    ``min_range`` 0, ``max_range`` the lookahead (100 m), ``field_of_view`` 0,
    ``radiation_type`` INFRARED (a stand-in for the CAV's forward range sensor).

``/cav_<i>/cmd_accel`` — ``geometry_msgs/AccelStamped``, published by the CAV node of slot ``i``
    ``header.stamp``: exactly the stamp of the odometry it answers. ``header.frame_id``: the id of
    the vehicle it commands (as in the odometry). ``accel.linear.x``: longitudinal acceleration,
    m/s^2, exactly one of the 7 action levels (:mod:`msgs_schema.actions`); every other component
    must be 0. Commands answering a terminal state are ignored (nothing follows it).

``/intersection/spec`` — ``std_msgs/String``, latched, once per run
    ``data``: JSON of the run's description (:class:`cav_core.spec.RunDescription`): ``run_id``,
    ``spec`` (every field of :class:`cav_core.spec.CavSpec`: what a CAV must know to turn its
    readings into an observation and a mask) and ``config`` (the environment's configuration).

``/intersection/step`` — ``diagnostic_msgs/DiagnosticArray``, one status named ``intersection``,
for the recorder and monitoring (CAV nodes do not need it: their inputs are their own topics,
plus, in the ``v2x`` observation mode, the other slots' ``odom`` and ``/intersection/junction``)
    ``header.stamp``: the state's ROS time (the same as that state's odometry).
    ``status[0].values`` (``KeyValue``, numbers written with ``repr`` so they parse back exactly):
    ``episode`` (0-based index in the run), ``seed``, ``step`` (0 after a reset),
    ``reward`` (team reward of the transition into this state; 0 at step 0), ``collisions``
    (collision events of that transition), ``terminated``, ``truncated``, ``run_done`` (no more
    episodes follow: nodes may exit), and per slot ``i``: ``vehicle_<i>`` (holder now),
    ``applied_<i>`` (action index applied in the transition, ``-1`` if none or if the fallback
    drove the slot), ``fallback_<i>`` (1 if the safe fallback drove slot ``i`` in the transition);
    vehicle ids here are SUMO's own;
    plus the run's cumulative ``late_commands``, ``invalid_commands`` and ``fallback_steps``.

``/intersection/junction`` — ``diagnostic_msgs/DiagnosticArray``, one status named ``junction``:
the road side's junction state (V2I), published with every state whenever the road side decides
(the shield on vehicles the policy drives, or the ``v2x`` observation); CAV nodes of the ``v2x``
observation mode read it (with every slot's ``odom``:
:data:`msgs_schema.observation.V2X_OBS_FIELDS`), the recorder records it (encoder and decoder:
:mod:`msgs_schema.junction`)
    ``header.stamp``: the state's ROS time (the same as that state's odometry).
    ``header.frame_id``: ``junction``; ``status[0].hardware_id``: ``road_side``.
    ``status[0].values``, per slot ``i``: ``state_<i>``, one of ``empty`` (no vehicle),
    ``held`` (approaching, not let in: its stop line is its obstacle under the shield),
    ``granted`` (approaching, let in now), ``inside`` (holds the junction: past its stop line)
    and ``deferred`` (holds the junction too, but SUMO still drives it until the road side can
    take it over safely, :mod:`cav_core.takeover`: its CAV's only action is the no-op);
    ``rank_<i>`` (place in the road side's order of urgency among the approaching vehicles, 0
    first; ``-1`` for the others); ``clearing_conflicts_<i>`` (vehicles of movements that
    conflict with slot ``i``'s still holding what it needs: under the box rule released ones
    still inside the junction, which no odometry reports any more; under the zone rule,
    :mod:`cav_core.zones`, those holding one of its zones); under the zone rule also
    ``zone_wait_<i>`` (rough time in seconds until the zone it waits for clears, 0: none, as
    Python's ``repr`` of a float). Integers as decimal text. Under the zone rule ``granted``
    means no zone is held for it, ``inside`` that it is committed (past its hold point or unable
    to stop before it); a vehicle allowed to follow a moving one up to a zone is ``held``.

What a viewer draws (Foxglove, RViz; :mod:`msgs_schema.scene` holds the encoding's pure half):
the bridge builds them only while somebody subscribes (the recorder by default, a Foxglove
server), and CAV nodes never read them.

``/intersection/road`` — ``visualization_msgs/MarkerArray``, latched, once per run
    The static road, in frame ``junction``: namespace ``lanes`` (a ``LINE_STRIP`` per lane along
    its centre line, ``scale.x`` its width), ``stop_lines`` (one ``LINE_LIST`` with a segment
    across the end of every incoming lane), ``junction`` (the junction box: a ``TRIANGLE_LIST``
    fill and a closed ``LINE_STRIP`` outline).

``/intersection/markers`` — ``visualization_msgs/MarkerArray``, one per state
    First a ``DELETEALL`` (the previous state's vehicles go), then every vehicle on the road as
    a ``CUBE`` of its SUMO length and width (1.5 m high) centred on the vehicle, yawed along its
    heading, in namespace ``vehicles/<role>``: ``human`` (no agent slot) or, for a slot vehicle,
    the road side's state of its slot (``held``, ``granted``, ``inside``, ``deferred``), ``cav``
    without a road side, or ``fallback`` when the safe fallback drove it in the transition; the
    cube's ``text`` is its run-unique vehicle id. Each slot vehicle also gets a
    ``TEXT_VIEW_FACING`` label (namespace ``labels``, same marker id as its cube): slot and
    speed. Every marker's header is the state's (frame ``junction``, sim time).

``/cav_<i>/pose`` — ``geometry_msgs/PoseStamped``, per state for every occupied slot
    The slot vehicle's pose as its odometry gives it (front bumper, yaw of the driving
    direction), for a viewer's pose display; an empty slot publishes nothing.

``/intersection/metrics`` — ``geometry_msgs/Vector3Stamped``, one per state (for plots)
    ``vector.x``: mean speed of every vehicle on the road (m/s), ``vector.y``: their mean fuel
    rate (ml/s; both NaN on an empty road: :mod:`sim_bridge.metrics`), ``vector.z``: vehicles on
    the road. Header: the state's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_SLOTS = 8
"""Agent slots, one per incoming lane of the 4-arm, 2-lanes-per-arm junction: the one place the
number is defined (:mod:`cav_core.layout` checks its slot table against it)."""
CLOCK_TOPIC = "/clock"
STEP_TOPIC = "/intersection/step"
JUNCTION_TOPIC = "/intersection/junction"
"""``diagnostic_msgs/DiagnosticArray``: the road side's junction state (V2I) of every state."""
RECORDER_READY_TOPIC = "/recorder/ready"
"""``std_msgs/Bool``, transient local: the recorder has matched every contract topic."""
SPEC_TOPIC = "/intersection/spec"
"""``std_msgs/String``, transient local (latched), published once per run by the bridge: the
run's description as JSON (:class:`cav_core.spec.RunDescription`: ``run_id``, the CAV spec and the
environment's configuration). The recorder writes it into every bag; the CAV nodes check it."""
CAV_WIRING_TOPIC = "/stack/cav_wiring"
"""``std_msgs/String``, transient local: each CAV node's own side of the start-up matching
(:class:`msgs_schema.wiring.NodeWiring` as JSON), republished whenever it changes; the bridge's
first step waits for every expected slot's."""
START_TOPIC = "/stack/start"
"""``std_msgs/String``, transient local, published by ``cav-launch`` once every managed node is
active: the run id whose bridge may take its first step (a bridge started with
``wait_for_start`` waits for it)."""
ROAD_TOPIC = "/intersection/road"
"""``visualization_msgs/MarkerArray``, latched: the static road (lanes, stop lines, junction)."""
MARKERS_TOPIC = "/intersection/markers"
"""``visualization_msgs/MarkerArray`` of every state: each vehicle as a box, slot labels."""
METRICS_TOPIC = "/intersection/metrics"
"""``geometry_msgs/Vector3Stamped`` of every state: mean speed, mean fuel rate, vehicles."""
JUNCTION_FRAME = "junction"
STEP_STATUS_NAME = "intersection"
JUNCTION_STATUS_NAME = "junction"
BRIDGE_TIMEOUT_S = 5.0
"""How long a follower of the bridge (a CAV node, the recorder) waits in silence before it
takes the bridge for gone: their ``bridge_timeout_s`` default, which ``cav-launch``
extends by its lockstep deadline (:func:`stack.launch.follower_timeout_s`)."""
QOS_DEPTH = 100
QOS_ENV = "CAV_QOS"
"""Environment variable that chooses the reliability of the per-state topics for every process
of a run (``cav-launch --qos`` sets it): one of :data:`QOS_RELIABILITIES`."""
QOS_RELIABILITIES = ("reliable", "best-effort")
"""The per-state topics' reliability choices; ``reliable`` is the default."""


def odom_topic(slot: int) -> str:
    return f"/cav_{slot}/odom"


def front_gap_topic(slot: int) -> str:
    return f"/cav_{slot}/front_gap"


def cmd_topic(slot: int) -> str:
    return f"/cav_{slot}/cmd_accel"


def pose_topic(slot: int) -> str:
    return f"/cav_{slot}/pose"


@dataclass(frozen=True)
class TopicSpec:
    """One contract topic: its name and ROS message type (``pkg/msg/Type``)."""

    name: str
    msgtype: str


def contract_topics(n_slots: int = N_SLOTS) -> tuple[TopicSpec, ...]:
    """Every topic of the contract, as the recorder records them."""
    topics = [
        TopicSpec(CLOCK_TOPIC, "rosgraph_msgs/msg/Clock"),
        TopicSpec(STEP_TOPIC, "diagnostic_msgs/msg/DiagnosticArray"),
        TopicSpec(JUNCTION_TOPIC, "diagnostic_msgs/msg/DiagnosticArray"),
        TopicSpec(SPEC_TOPIC, "std_msgs/msg/String"),
    ]
    for slot in range(n_slots):
        topics += [
            TopicSpec(odom_topic(slot), "nav_msgs/msg/Odometry"),
            TopicSpec(front_gap_topic(slot), "sensor_msgs/msg/Range"),
            TopicSpec(cmd_topic(slot), "geometry_msgs/msg/AccelStamped"),
        ]
    return tuple(topics)


def viz_topics(n_slots: int = N_SLOTS) -> tuple[TopicSpec, ...]:
    """The topics a viewer draws (recorded unless the recorder's ``markers`` is off)."""
    return (
        TopicSpec(ROAD_TOPIC, "visualization_msgs/msg/MarkerArray"),
        TopicSpec(MARKERS_TOPIC, "visualization_msgs/msg/MarkerArray"),
        TopicSpec(METRICS_TOPIC, "geometry_msgs/msg/Vector3Stamped"),
        *(TopicSpec(pose_topic(slot), "geometry_msgs/msg/PoseStamped") for slot in range(n_slots)),
    )


LATCHED_TOPICS = frozenset({SPEC_TOPIC, ROAD_TOPIC})
"""Recorded topics published once per run with transient-local durability."""


def run_vehicle_id(sumo_id: str, episode: int) -> str:
    """The vehicle id the contract carries: ``<SUMO id>/<episode>``, unique over a run (SUMO
    reuses ids such as ``init_0_0`` in every episode, and a CAV node must see a new vehicle)."""
    return f"{sumo_id}/{episode}"


def parse_run_vehicle_id(vehicle_id: str) -> tuple[str, int]:
    """``(SUMO id, episode)`` of a run-unique vehicle id; ``ValueError`` if malformed."""
    sumo_id, sep, episode = vehicle_id.rpartition("/")
    if not sep or not sumo_id or not episode.isdigit():
        raise ValueError(f"vehicle id {vehicle_id!r} is not '<sumo id>/<episode>'")
    return sumo_id, int(episode)


def sensed_gap(front_gap_m: float) -> float:
    """The head-to-tail distance as the CAV's range sensor reports it: ``sensor_msgs/Range``
    carries float32, so the mask always sees the float32 value (``inf``: no leader)."""
    return float(np.float32(front_gap_m))


def step_stamp_ns(state_index: int, step_length_s: float) -> int:
    """ROS time (ns) of the ``state_index``-th state published in a run (0, 1, 2, ...)."""
    return state_index * round(step_length_s * 1e9)
