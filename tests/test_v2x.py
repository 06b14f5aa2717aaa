"""The V2X observation over ROS: the junction topic's encoder and decoder, the node's observation
from its messages, and a lockstep stack of ``v2x`` nodes equal to the environment bit for bit."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cav_core.shield import CONFLICTS, JunctionState, junction_state
from cav_core.spec import CavSpec
from cav_core.v2x import observe_agent
from cav_nodes.policies import NetworkPolicy, TeamPolicy, make_agent_policy
from msgs_schema import topics
from msgs_schema.junction import (
    JUNCTION_STATES,
    JunctionReport,
    decode_junction,
    decode_junction_values,
    junction_values,
)
from msgs_schema.records import OdomReading

N = topics.N_SLOTS
V2X_SPEC = CavSpec(junction_entry_m=10.4, **CavSpec.layout_fields("v2x"))
PAPER_SPEC = CavSpec(junction_entry_m=10.4)


# ------------------------------------------------------------------------ encoder and decoder
@st.composite
def road_side_states(draw):
    """The road side's decisions for random slot vehicles: occupancy, stop-line distances (some
    inside the junction), speeds, released vehicles still clearing and SUMO-driven slots."""
    occupied = draw(st.lists(st.booleans(), min_size=N, max_size=N))
    stop = [draw(st.floats(-8.0, 90.0)) if here else math.inf for here in occupied]
    speeds = [draw(st.floats(0.0, 15.0)) if here else 0.0 for here in occupied]
    clearing = draw(st.lists(st.integers(0, N - 1), max_size=4))
    deferred = [s for s in range(N) if occupied[s] and draw(st.booleans()) and draw(st.booleans())]
    state = junction_state(occupied, stop, speeds, clearing, conflicts=CONFLICTS,
                           sumo_driven=deferred)
    return occupied, state, deferred


@given(road_side_states(), st.integers(0, 2**62))
def test_junction_values_round_trip(drawn, stamp: int) -> None:
    occupied, state, deferred = drawn
    values = junction_values(occupied, state, deferred)
    assert [k for k, _ in values] == [
        f"{name}_{i}" for i in range(N) for name in ("state", "rank", "clearing_conflicts")
    ]
    report = decode_junction_values(values, stamp)
    assert report.stamp_ns == stamp
    assert report.granted == tuple(state.granted) and report.inside == tuple(state.inside)
    assert report.rank == tuple(state.rank)
    assert report.clearing_conflicts == tuple(state.clearing_conflicts)
    assert report.deferred == tuple(s in deferred for s in range(N))
    assert report.occupied == tuple(occupied)
    assert set(report.states) <= set(JUNCTION_STATES)
    # KeyValue-like objects (an rclpy or rosbags message's values) and a mapping decode alike.
    as_messages = [SimpleNamespace(key=k, value=v) for k, v in values]
    assert decode_junction_values(as_messages, stamp) == report
    assert decode_junction_values(dict(values), stamp) == report


def test_junction_values_refuse_a_contradicting_state() -> None:
    empty = [False] * N
    state = JunctionState([math.inf] * N, [True] + [False] * (N - 1), [False] * N, [-1] * N,
                          [0] * N)
    with pytest.raises(ValueError, match="slot 0 is empty"):
        junction_values(empty, state)
    both = JunctionState([math.inf] * N, [True] + [False] * (N - 1), [True] + [False] * (N - 1),
                         [0] + [-1] * (N - 1), [0] * N)
    with pytest.raises(ValueError, match="both granted and inside"):
        junction_values([True] + [False] * (N - 1), both)
    approaching = JunctionState([math.inf] * N, [False] * N, [False] * N, [0] + [-1] * (N - 1),
                                [0] * N)
    with pytest.raises(ValueError, match="deferred"):
        junction_values([True] + [False] * (N - 1), approaching, deferred=[0])
    with pytest.raises(ValueError, match="one entry per slot"):
        junction_values([True] * (N - 1), approaching)


def test_junction_decoder_names_what_is_wrong() -> None:
    state = junction_state([False] * N, [math.inf] * N, [0.0] * N)
    values = dict(junction_values([False] * N, state))
    with pytest.raises(ValueError, match="rank_3"):
        decode_junction_values({k: v for k, v in values.items() if k != "rank_3"})
    with pytest.raises(ValueError, match="unknown junction state"):
        decode_junction_values({**values, "state_2": "teleported"})
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=5)),
                          status=[])
    with pytest.raises(ValueError, match="expected one 'junction' status"):
        decode_junction(msg)
    msg.status = [SimpleNamespace(name=topics.JUNCTION_STATUS_NAME,
                                  values=[SimpleNamespace(key=k, value=v)
                                          for k, v in values.items()])]
    assert decode_junction(msg).stamp_ns == 1_000_000_005


def test_junction_message_round_trip_through_cdr_and_the_bag_typestore() -> None:
    """The bridge's message, serialized as DDS sends it, decodes the same in a node (rclpy) and
    in the bag reader (``rosbags``); a reused message is rewritten in place."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message, serialize_message

    from sim_bridge.bags import TYPESTORE
    from sim_bridge.bridge_node import encode_junction

    occupied = [True, False, True, True, False, False, True, False]
    stop = [30.0, math.inf, -2.0, 4.0, math.inf, math.inf, 12.0, math.inf]
    state = junction_state(occupied, stop, [10.0, 0.0, 5.0, 0.0, 0.0, 0.0, 8.0, 0.0], [1],
                           sumo_driven=[6])
    values = junction_values(occupied, state, [6])
    stamp = 123_400_000_000
    expected = decode_junction_values(values, stamp)
    assert expected.states[6] == "deferred" and expected.states[2] == "inside"
    reused = encode_junction(0, junction_values([False] * N, junction_state(
        [False] * N, [math.inf] * N, [0.0] * N)))
    for msg in (encode_junction(stamp, values), encode_junction(stamp, values, reused)):
        assert msg.header.frame_id == topics.JUNCTION_FRAME
        assert decode_junction(msg) == expected
        data = serialize_message(msg)
        assert decode_junction(deserialize_message(data, DiagnosticArray)) == expected
        bag_msg = TYPESTORE.deserialize_cdr(data, "diagnostic_msgs/msg/DiagnosticArray")
        assert decode_junction(bag_msg) == expected


def test_the_junction_topic_is_a_contract_topic() -> None:
    contract = {spec.name: spec.msgtype for spec in topics.contract_topics()}
    assert contract[topics.JUNCTION_TOPIC] == "diagnostic_msgs/msg/DiagnosticArray"


# ------------------------------------------------------------------------ the node's observation
def test_observe_agent_needs_the_peers_and_the_junction_in_v2x_only() -> None:
    reading = OdomReading(0, "a/0", -1.6, 50.0, 0.0, 1.0, 5.0)
    junction = decode_junction_values(
        junction_values([True] + [False] * (N - 1),
                        junction_state([True] + [False] * (N - 1), [39.6] + [math.inf] * (N - 1),
                                       [5.0] + [0.0] * (N - 1))))
    obs, mask = observe_agent(PAPER_SPEC, 0, reading, math.inf)
    assert len(obs) == 10
    assert observe_agent(PAPER_SPEC, 0, reading, math.inf, None, junction) == (obs, mask)
    with pytest.raises(ValueError, match="needs every slot's odometry"):
        observe_agent(V2X_SPEC, 0, reading, math.inf)
    readings: list[OdomReading | None] = [reading] + [None] * (N - 1)
    v2x, v2x_mask = observe_agent(V2X_SPEC, 0, reading, math.inf, readings, junction)
    assert len(v2x) == 49 and v2x[:10] == obs and v2x_mask == mask
    assert v2x[-4:] == (1.0, 0.0, 0.0, 0.0)  # granted, first in order, nothing held, no wait
    empty, empty_mask = observe_agent(V2X_SPEC, 1, None, math.inf, readings, junction)
    assert empty == (0.0,) * 49 and empty_mask == [1 if a == 3 else 0 for a in range(7)]


def test_untrained_network_follows_the_specs_layout() -> None:
    """``untrained`` is sized for the spec's layout; the paper's is the network it always was."""
    import torch

    paper, v2x, default = (make_agent_policy("untrained", 0, spec=spec)
                           for spec in (PAPER_SPEC, V2X_SPEC, None))
    assert isinstance(paper, NetworkPolicy) and isinstance(v2x, NetworkPolicy)
    assert isinstance(default, NetworkPolicy)
    assert paper.network.config.obs_dim == 10 and v2x.network.config.obs_dim == 49
    assert all(torch.equal(a, b) for a, b in zip(default.network.parameters(),
                                                 paper.network.parameters(), strict=True))


def _published(env) -> tuple[list[OdomReading | None], list[float], JunctionReport | None]:
    """What the bridge publishes of the environment's state, decoded as a node decodes it (no
    junction state without a road side)."""
    readings = env.readings
    if env.junction is None:
        return readings, list(env.obstacle_gaps_m), None
    driven = set(env.policy_slots())
    occupied = [vid is not None for vid in env.holders]
    deferred = [s for s in range(N) if occupied[s] and s not in driven]
    values = junction_values(occupied, env.junction, deferred)
    return readings, list(env.obstacle_gaps_m), decode_junction_values(values)


@pytest.mark.sumo
@pytest.mark.parametrize(
    ("obs_mode", "model"), [("v2x", "zones"), ("paper", "zones"), ("v2x", "box"), ("paper", "box"),
                            ("v2v", "zones"), ("v2v", "none")]
)
def test_observe_agent_of_the_published_state_equals_the_environments_rows(
    obs_mode: str, model: str
) -> None:
    """A warm start with slots SUMO still drives: from what the bridge publishes (readings, front
    gaps, the junction state through its encoder and decoder), :func:`observe_agent` gives the
    environment's observation rows and masks bit for bit, every step, in both modes."""
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv

    env = IntersectionEnv(EnvConfig.from_kwargs(warmup_steps=100, warmup_driver="sumo",
                                                episode_steps=40,
                                                obs=obs_mode, road_side=model))
    try:
        team = TeamPolicy.build("accelerate")
        env.reset(seed=31)
        deferred_seen = done = False
        while not done:
            readings, gaps, junction = _published(env)
            deferred_seen |= junction is not None and any(junction.deferred)
            want_obs, want_avail = np.array(env.get_obs()), np.array(env.get_avail_actions())
            for slot in range(N):
                obs, mask = observe_agent(env.spec, slot, readings[slot], gaps[slot], readings,
                                          junction)
                assert np.array_equal(np.asarray(obs, dtype=np.float32), want_obs[slot])
                assert np.array_equal(np.asarray(mask, dtype=np.int8), want_avail[slot])
            _, terminated, info = env.step(team.act(env.get_obs(), env.get_avail_actions(),
                                                    env.holders))
            done = terminated or info["truncated"]
        # Under the box rule the seed exercises the no-op-only mask of a SUMO-driven slot.
        assert deferred_seen or model in ("zones", "none")
    finally:
        env.close()


def test_a_v2x_bag_without_the_junction_topic_is_refused_naming_it() -> None:
    from bags.decode import BagError, _episodes

    readings = {f"odom{i}": OdomReading(0, None) for i in range(N)}
    gaps = {f"gap{i}": math.inf for i in range(N)}
    states: dict[int, dict[str, object]] = {0: {"status": None, **readings, **gaps}}
    with pytest.raises(BagError, match=r"'v2x'.*/intersection/junction.*has none"):
        _episodes(Path("old-bag"), states, V2X_SPEC)


@pytest.mark.ros
@pytest.mark.parametrize("mode", ["paper", "v2x", "v2v"])
def test_a_cav_node_subscribes_to_what_its_mode_needs(monkeypatch, mode: str) -> None:
    """In process, on a domain of its own: a ``paper`` node reads its own slot's topics (and,
    under the shield, the junction state for its deferred flag; without it, nothing else), a
    ``v2x`` node every slot's odometry and the junction state too (never another's gap)."""
    import rclpy

    from cav_nodes.cav_node import CavNode
    from tests.ros_helpers import fresh_domain_id

    if mode == "v2v":  # a real map: what the v2v observation reads
        from sim_bridge.cav_spec import spec_for
        from sim_bridge.config import EnvConfig
        from sim_bridge.scenario import generate

        config = EnvConfig.from_kwargs(obs="v2v")
        spec = spec_for(config, generate(config.scenario))
    else:
        spec = CavSpec(junction_entry_m=10.4, **CavSpec.layout_fields(mode))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(fresh_domain_id()))
    rclpy.init(args=["--ros-args", "-p", "slot:=2", "-p", f"spec_json:='{spec.to_json()}'"])
    try:
        node = CavNode(2)
        try:
            names = {sub.topic_name for sub in node.subscriptions}
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    own = {topics.SPEC_TOPIC, topics.odom_topic(2), topics.front_gap_topic(2)}
    if mode == "paper":
        assert names == own | {topics.JUNCTION_TOPIC}  # the spec is shielded
    elif mode == "v2v":  # every odometry, and under the shield its deferred flag
        assert names == own | {topics.odom_topic(j) for j in range(N)} | {topics.JUNCTION_TOPIC}
    else:
        assert names == own | {topics.odom_topic(j) for j in range(N)} | {topics.JUNCTION_TOPIC}


# ------------------------------------------------------------------------ the stack
@pytest.mark.ros
@pytest.mark.sumo
@pytest.mark.parametrize(
    ("obs_mode", "model", "policy"),
    [("v2x", "zones", "untrained"), ("paper", "zones", "untrained"),
     ("paper", "box", "untrained"), ("v2x", "zones", "glide"), ("v2v", "none", "untrained"),
     ("v2v", "none", "v2v-fcfs")],
)
def test_lockstep_stack_equals_the_environment_and_its_bag_decodes(
    tmp_path: Path, obs_mode: str, model: str, policy: str
) -> None:
    """Warm-started so the junction is busy: with ``--set obs=v2x`` every CAV node reads all
    slots' odometry and the junction state, with ``obs=paper`` its own topics and its deferred
    flag; under the zone rule (the default) and the box rule alike, the stack's records, the
    recorded bag's observations and masks and the applied actions equal the in-process run's of
    the same (untrained, layout-sized) network bit for bit, and so do the ``glide`` rule's, which
    reads the V2X entries. Under the box rule some slots are still SUMO's on this seed (the
    no-op-only mask travels through the junction state)."""
    from bags.decode import read_bag
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv
    from tests.ros_helpers import (
        PATIENT,
        fresh_domain_id,
        launch_argv,
        process_group,
        replay_in_process,
        ros_env,
    )

    bag, out, run_dir = tmp_path / "bag", tmp_path / "out.json", tmp_path / "run"
    domain = fresh_domain_id()
    overrides = {"obs": obs_mode, "episode_steps": 40, "warmup_steps": 100,
                 "warmup_driver": "sumo", "road_side": model}
    sets = [arg for k, v in overrides.items() for arg in ("--set", f"{k}={v}")]
    argv = launch_argv(*PATIENT, "--episodes", "2", "--seed", "31", "--policy", policy, *sets,
                       "--record", str(bag), "--json", str(out), "--run-dir", str(run_dir),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    report = json.loads(out.read_text())
    assert [e["seed"] for e in report["episodes"]] == [31, 32]
    assert all(e["fallback_steps"] == 0 and e["invalid_commands"] == 0
               for e in report["episodes"])

    env = IntersectionEnv(EnvConfig.from_kwargs(**overrides))
    try:
        reference = replay_in_process(
            report, env, TeamPolicy.build(policy, spec=env.spec))
    finally:
        env.close()
    width = {"v2x": 49, "v2v": 90, "paper": 10}[obs_mode]
    assert reference[0].obs.shape == (41, N, width)
    if obs_mode != "paper":
        assert reference[0].obs[:, :, 10:].any()  # the V2X or V2V entries say something

    contents = read_bag(bag)
    assert contents.spec.obs_mode == obs_mode
    assert [e.seed for e in contents.episodes] == [31, 32]
    for got, want in zip(contents.episodes, reference, strict=True):
        assert got.equals(want) == []

    from rosbags.rosbag2 import Reader

    from sim_bridge.bags import TYPESTORE

    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic == topics.JUNCTION_TOPIC]
        junction = [decode_junction(TYPESTORE.deserialize_cdr(raw, c.msgtype))
                    for c, _, raw in reader.messages(connections=connections)]
    if model == "none":  # no road side: no junction state on the wire
        assert junction == []
        return
    assert len(junction) == 2 * 41
    if model == "box":
        assert any(any(r.deferred) for r in junction)  # slots SUMO drove: the no-op-only mask
    else:
        assert any(any(w > 0 for w in r.zone_wait_s) for r in junction)  # zone waits published
    assert any(any(r.granted) for r in junction) and any(
        s == "held" for r in junction for s in r.states)
