"""What a viewer sees: markers on the wire and in bags, the live Foxglove server, the animation.

- pure: the boxes' geometry, the marker encoding through CDR and back, the layout file, the
  frames' drawing;
- SUMO: the road from the generated network, the vehicles from a running environment;
- ROS: one run of the whole stack with ``--record`` and ``--foxglove``, joined live by a
  WebSocket client with the Foxglove subprotocol; its bag read by the independent reader
  (``mcap`` + ``mcap-ros2-support``) and animated by ``cav-bag render``; a lean bag without
  markers.

Every ROS process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a domain id of its own
and is killed at the end whatever happened.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
import subprocess
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from msgs_schema import scene, topics
from msgs_schema.records import StepStatus
from msgs_schema.scene import VehicleBox, box_from_front, role_of
from tests.ros_helpers import fresh_domain_id, launch_argv, process_group, ros_env


def _quat(yaw: float) -> tuple[float, float]:
    return math.sin(yaw / 2), math.cos(yaw / 2)


def _flat(points: list[tuple[float, float]]) -> list[float]:
    return [c for point in points for c in point]


def _boxes() -> list[VehicleBox]:
    return [
        box_from_front("c1/0", 2, scene.HELD, (10.0, -1.6), *_quat(math.pi), 5.0, 1.8, 7.25),
        box_from_front("c2/0", 5, scene.FALLBACK, (-3.0, 20.0), *_quat(-math.pi / 2), 4.5, 1.7,
                       0.04),
        box_from_front("h1/0", -1, scene.HUMAN, (0.5, -30.0), *_quat(math.pi / 2), 5.0, 1.8),
    ]


# ---------------------------------------------------------------------------------- pure
def test_marker_numbers_are_the_interface_s() -> None:
    from visualization_msgs.msg import Marker

    assert (scene.CUBE, scene.LINE_STRIP, scene.LINE_LIST, scene.TEXT_VIEW_FACING,
            scene.TRIANGLE_LIST) == (Marker.CUBE, Marker.LINE_STRIP, Marker.LINE_LIST,
                                     Marker.TEXT_VIEW_FACING, Marker.TRIANGLE_LIST)
    assert (scene.ADD, scene.DELETEALL) == (Marker.ADD, Marker.DELETEALL)


def test_a_box_stands_behind_its_front_bumper_along_its_heading() -> None:
    box = box_from_front("v/0", 0, scene.CAV, (10.0, 2.0), *_quat(math.pi / 2), 5.0, 2.0)
    assert (box.x_m, box.y_m) == pytest.approx((10.0, -0.5))  # heading north: 2.5 m south
    assert box.front() == pytest.approx((10.0, 2.0))
    # front left, front right, rear right, rear left (heading north: left is west)
    assert _flat(box.corners()) == pytest.approx(_flat([(9, 2), (11, 2), (11, -3), (9, -3)]))
    assert role_of(-1, scene.GRANTED, True) == scene.HUMAN
    assert role_of(3, scene.GRANTED, True) == scene.FALLBACK
    assert role_of(3, scene.GRANTED, False) == scene.GRANTED
    assert role_of(3, None, False) == scene.CAV
    assert role_of(3, "empty", False) == scene.CAV


def test_vehicle_markers_survive_cdr_and_decode_into_the_same_boxes() -> None:
    """Encoded with rclpy, serialized to CDR, read back with the rosbags typestore (what a bag
    reader sees) and decoded: the same boxes, speeds as the labels round them; a smaller next
    state leaves no stale marker behind (the encoder reuses its markers)."""
    from rclpy.serialization import serialize_message

    from msgs_schema.codec import VehicleMarkers
    from sim_bridge.bags import TYPESTORE

    encoder = VehicleMarkers()
    boxes = _boxes()
    msg = encoder.encode(1_234_500_000, boxes)
    assert msg.markers[0].action == scene.DELETEALL
    assert len(msg.markers) == 1 + len(boxes) + 2  # DELETEALL, cubes, a label per slot vehicle
    raw = serialize_message(msg)
    frame = scene.decode_vehicle_markers(
        TYPESTORE.deserialize_cdr(raw, "visualization_msgs/msg/MarkerArray"))
    assert frame.stamp_ns == 1_234_500_000
    for got, want in zip(frame.boxes, boxes, strict=True):
        assert (got.vehicle_id, got.slot, got.role) == (want.vehicle_id, want.slot, want.role)
        assert (got.x_m, got.y_m, got.qz, got.qw) == (want.x_m, want.y_m, want.qz, want.qw)
        assert (got.length_m, got.width_m) == (want.length_m, want.width_m)
    assert [b.speed_mps for b in frame.boxes[:2]] == [7.2, 0.0]  # one decimal, as labelled
    assert math.isnan(frame.boxes[2].speed_mps)
    again = scene.decode_vehicle_markers(encoder.encode(1_234_600_000, boxes[2:]))
    assert again.stamp_ns == 1_234_600_000
    assert [b.vehicle_id for b in again.boxes] == ["h1/0"]
    assert scene.decode_vehicle_markers(encoder.encode(5, [])).boxes == ()


def test_road_markers_decode_into_the_road() -> None:
    from msgs_schema.codec import encode_road_markers

    road = scene.RoadGeometry(
        (scene.Lane("a_0", ((-50.0, -1.6), (-8.0, -1.6)), 3.2),
         scene.Lane("b_0", ((8.0, 1.6), (50.0, 1.6)), 3.2)),
        (((-8.0, 0.0), (-8.0, -3.2)),),
        ((-8.0, -8.0), (8.0, -8.0), (8.0, 8.0), (-8.0, 8.0)),
    )
    msg = encode_road_markers(road, 0)
    assert scene.decode_road_markers(msg) == road
    fill = next(m for m in msg.markers if m.type == scene.TRIANGLE_LIST)
    assert len(fill.points) == 3 * 4  # a fan of 4 triangles covers the square


def test_the_shipped_layout_is_the_module_s_and_names_real_topics() -> None:
    from viz.layout import LAYOUT_PATH, layout_json

    assert LAYOUT_PATH.read_text() == layout_json(), "run `python -m viz.layout`"
    layout = json.loads(layout_json())
    known = {spec.name for spec in topics.contract_topics() + topics.viz_topics()}
    panels = layout["configById"]
    assert {key.partition("!")[0] for key in panels} == {"3D", "Plot", "DiagnosticStatusPanel"}
    plotted = [p["value"].partition(".")[0] for key, c in panels.items() if key.startswith("Plot")
               for p in c["paths"]]
    shown = [t for key, c in panels.items() if key.startswith("3D") for t in c["topics"]]
    diagnostics = [c["topicToRender"] for key, c in panels.items()
                   if key.startswith("DiagnosticStatusPanel")]
    assert set(plotted + shown + diagnostics) <= known
    assert {topics.MARKERS_TOPIC, topics.ROAD_TOPIC} <= set(shown)

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(
            node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)


def test_a_drawn_frame_places_every_box_where_it_is() -> None:
    from viz.render import State, View, draw_frame, draw_road

    road = scene.RoadGeometry((scene.Lane("a_0", ((-60.0, 0.0), (60.0, 0.0)), 3.2),), (), ())
    view = View.of_road(road)
    status = StepStatus(0, 0, 7, 3, 0.0, 0, False, False, False, (None,) * 8, (-1,) * 8,
                        (False,) * 8)
    state = State(0, status, tuple(_boxes()), 8.0, 1.5, 3)
    drawing = draw_frame(draw_road(road, view), view, state, 3, 10)
    assert set(drawing.polygons) == {b.vehicle_id for b in _boxes()}
    for box in _boxes():
        drawn = [view.to_world(px, py) for px, py in drawing.polygons[box.vehicle_id]]
        assert _flat(drawn) == pytest.approx(_flat(box.corners()), abs=1e-9)
        px, py = view.to_px(box.x_m, box.y_m)
        assert drawing.image.getpixel((round(px), round(py))) == scene.ROLE_COLOURS[box.role]


# ---------------------------------------------------------------------------------- SUMO
@pytest.mark.sumo
def test_the_road_has_a_stop_line_at_the_end_of_every_incoming_lane(make_pymarl_env) -> None:
    from sim_bridge.scene import road_geometry

    env = make_pymarl_env()
    road = road_geometry(env.files.net)
    entry = env.files.junction_entry_m
    assert len(road.stop_lines) == topics.N_SLOTS
    for a, b in road.stop_lines:
        mid = ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
        assert max(abs(mid[0]), abs(mid[1])) == pytest.approx(entry, abs=0.05)
        assert math.dist(a, b) == pytest.approx(env.config.scenario.lane_width_m, abs=1e-6)
    assert len(road.junction_outline) >= 4
    assert max(max(abs(x), abs(y)) for x, y in road.junction_outline) <= entry + 0.5
    assert len(road.lanes) == 16  # 4 arms x 2 lanes in, 2 lanes out


@pytest.mark.sumo
def test_every_vehicle_on_the_road_gets_a_box_and_slot_boxes_stand_on_the_readings(
    make_pymarl_env,
) -> None:
    from sim_bridge.scene import vehicle_boxes

    env = make_pymarl_env(warmup_steps=100)
    env.reset(seed=4)
    for _ in range(30):  # each slot's first available action (accelerating where it may)
        env.step([list(row).index(1) for row in env.get_avail_actions()])
    boxes = vehicle_boxes(env, episode=0, fallback_slots={1})
    assert sorted(b.vehicle_id for b in boxes) == sorted(f"{v}/0" for v in env.vehicle_ids)
    for slot, vid in enumerate(env.holders):
        if vid is None:
            continue
        box = next(b for b in boxes if b.vehicle_id == f"{vid}/0")
        reading = env.readings[slot]
        assert box.slot == slot
        assert box.front() == pytest.approx((reading.x_m, reading.y_m), abs=1e-9)
        assert (box.qz, box.qw) == (reading.qz, reading.qw)
        assert box.role == (scene.FALLBACK if slot == 1 else box.role)
        assert box.role != scene.HUMAN
    humans = [b for b in boxes if b.slot < 0]
    assert humans and all(b.role == scene.HUMAN for b in humans)
    assert all((b.length_m, b.width_m) == (5.0, 1.8) for b in boxes)


# ---------------------------------------------------------------------------------- inputs
def test_launch_refuses_a_taken_foxglove_port_and_no_markers_without_a_bag(
    tmp_path: Path, capsys,
) -> None:
    from stack.launch import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["--foxglove", str(port), "--episodes", "1"]) == 2
        assert f"--foxglove {port}: cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err
    assert main(["--foxglove", "70000"]) == 2
    assert "must be a TCP port" in capsys.readouterr().err
    assert main(["--no-markers"]) == 2
    assert "--no-markers only changes what --record writes" in capsys.readouterr().err


def test_render_refuses_what_it_cannot_draw(tmp_path: Path, capsys) -> None:
    from bags import cli as bag_cli

    assert bag_cli.main(["render", str(tmp_path), "--out", str(tmp_path / "a.gif")]) == 1
    assert "has no metadata.yaml" in capsys.readouterr().err
    assert bag_cli.main(["render", str(tmp_path), "--out", str(tmp_path / "a.avi")]) == 1
    assert "must be a .gif or an .mp4" in capsys.readouterr().err


# ---------------------------------------------------------------------------------- ROS
def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class LiveRun:
    bag: Path
    report: dict[str, Any]
    subprotocol: str | None
    server_info: dict[str, Any]
    channels: dict[str, dict[str, Any]]
    """Advertised channels by topic."""
    received: dict[str, list[bytes]]
    """Payloads received per topic."""
    log: str


async def _join(port: int, proc: subprocess.Popen, wanted: set[str], timeout_s: float) -> dict:
    """Connect to the live server (retrying until it listens), subscribe to ``wanted`` and
    collect messages until the run ends."""
    import websockets

    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}",
                                          subprotocols=["foxglove.sdk.v1"], open_timeout=2)
            break
        except (OSError, TimeoutError, websockets.InvalidHandshake):
            if proc.poll() is not None or loop.time() > deadline:
                raise
            await asyncio.sleep(0.2)
    result: dict[str, Any] = {"subprotocol": ws.subprotocol, "channels": {}, "server_info": {},
                              "received": defaultdict(list)}
    by_subscription: dict[int, str] = {}
    async with ws:
        while loop.time() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                if proc.poll() is not None:
                    break
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "serverInfo":
                    result["server_info"] = op
                elif op["op"] == "advertise":
                    subscriptions = []
                    for channel in op["channels"]:
                        result["channels"][channel["topic"]] = channel
                        if channel["topic"] in wanted:
                            sub_id = len(by_subscription) + 1
                            by_subscription[sub_id] = channel["topic"]
                            subscriptions.append({"id": sub_id, "channelId": channel["id"]})
                    if subscriptions:
                        await ws.send(json.dumps({"op": "subscribe",
                                                  "subscriptions": subscriptions}))
            elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                sub_id = int.from_bytes(frame[1:5], "little")
                result["received"][by_subscription[sub_id]].append(bytes(frame[13:]))
    return result


@pytest.fixture(scope="module")
def live_run(tmp_path_factory: pytest.TempPathFactory) -> LiveRun:
    """The stack with --record and --foxglove (real time, so a viewer watches it happen),
    joined by a WebSocket client for the whole run."""
    folder = tmp_path_factory.mktemp("live")
    bag, report, run_dir = folder / "bag", folder / "run.json", folder / "run"
    port, domain = _free_port(), fresh_domain_id()
    argv = launch_argv("--episodes", "2", "--seed", "12", "--policy", "accelerate",
                       "--set", "episode_steps=40", "--set", "warmup_steps=100",
                       "--mode", "realtime", "--record", str(bag), "--json", str(report),
                       "--run-dir", str(run_dir), "--domain-id", str(domain),
                       "--foxglove", str(port))
    wanted = {topics.MARKERS_TOPIC, topics.ROAD_TOPIC, topics.STEP_TOPIC, topics.METRICS_TOPIC,
              topics.odom_topic(0), topics.pose_topic(0), topics.SPEC_TOPIC}
    with process_group(argv, ros_env(domain)) as proc:
        joined = asyncio.run(_join(port, proc, wanted, timeout_s=240))
        assert proc.wait(timeout=120) == 0
    log = (run_dir / "logs" / "foxglove.log").read_text()
    return LiveRun(bag, json.loads(report.read_text()), joined["subprotocol"],
                   joined["server_info"], joined["channels"], joined["received"], log)


def _decoder(channel: dict[str, Any]):
    """A decoder built from the schema the server advertised (mcap-ros2-support's)."""
    from mcap_ros2._dynamic import generate_dynamic

    assert channel["schemaEncoding"] == "ros2msg" and channel["encoding"] == "cdr"
    return generate_dynamic(channel["schemaName"], channel["schema"])[channel["schemaName"]]


@pytest.mark.ros
@pytest.mark.sumo
def test_a_websocket_client_joins_the_live_run_and_decodes_what_it_streams(
    live_run: LiveRun,
) -> None:
    assert live_run.subprotocol == "foxglove.sdk.v1"
    assert live_run.server_info["name"] == "cav-intersection"
    assert "Foxglove WebSocket server on ws://127.0.0.1:" in live_run.log
    expected = {spec.name: spec.msgtype for spec in topics.contract_topics() + topics.viz_topics()}
    assert {t: c["schemaName"] for t, c in live_run.channels.items()} == expected
    got = live_run.received
    # Latched: the road and the spec reach a client that joined after they were published.
    road = scene.decode_road_markers(_decoder(live_run.channels[topics.ROAD_TOPIC])(
        got[topics.ROAD_TOPIC][0]))
    assert len(road.stop_lines) == topics.N_SLOTS and road.lanes
    spec = _decoder(live_run.channels[topics.SPEC_TOPIC])(got[topics.SPEC_TOPIC][0])
    assert json.loads(spec.data)["run_id"]
    # Per state: markers, odometry, metrics, step status, poses, all decoding.
    assert len(got[topics.MARKERS_TOPIC]) >= 20
    decode = {t: _decoder(live_run.channels[t]) for t in got}
    frames = [scene.decode_vehicle_markers(decode[topics.MARKERS_TOPIC](d))
              for d in got[topics.MARKERS_TOPIC]]
    odom = {}
    for data in got[topics.odom_topic(0)]:
        msg = decode[topics.odom_topic(0)](data)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        odom[stamp] = msg
    matched = 0
    for frame in frames:
        msg = odom.get(frame.stamp_ns)
        if msg is None or not msg.child_frame_id:
            continue
        box = next(b for b in frame.boxes if b.slot == 0)
        assert box.vehicle_id == msg.child_frame_id
        assert box.front() == pytest.approx((msg.pose.pose.position.x, msg.pose.pose.position.y),
                                            abs=1e-9)
        matched += 1
    assert matched >= 10
    steps = [decode[topics.STEP_TOPIC](d) for d in got[topics.STEP_TOPIC]]
    assert all(s.status[0].name == topics.STEP_STATUS_NAME for s in steps)
    metrics = [decode[topics.METRICS_TOPIC](d) for d in got[topics.METRICS_TOPIC]]
    assert any(m.vector.z > 0 and m.vector.x >= 0 for m in metrics)
    assert got[topics.pose_topic(0)]


def _independent_read(bag: Path) -> dict[str, list[Any]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    messages: dict[str, list[Any]] = defaultdict(list)
    with next(bag.glob("*.mcap")).open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            messages[channel.topic].append(msg)
    return messages


def _stamp(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


@pytest.mark.ros
@pytest.mark.sumo
def test_the_bag_s_markers_match_its_odometry_step_by_step(live_run: LiveRun) -> None:
    """Read with mcap + mcap-ros2-support: every state's markers hold one box per vehicle on
    the road (as the metrics count them) and each slot's box stands on its odometry."""
    messages = _independent_read(live_run.bag)
    assert len(messages[topics.ROAD_TOPIC]) == 1
    states = len(messages[topics.STEP_TOPIC])
    # Two episodes of 40 steps, each after a 100-step warm-up the CAV nodes drove: the bag holds
    # the warm-up's states too (at negative steps).
    assert len(messages[topics.MARKERS_TOPIC]) == states == 2 * (100 + 41)
    frames = {f.stamp_ns: f for f in map(scene.decode_vehicle_markers,
                                         messages[topics.MARKERS_TOPIC])}
    counts = {_stamp(m): int(m.vector.z) for m in messages[topics.METRICS_TOPIC]}
    assert {stamp: len(f.boxes) for stamp, f in frames.items()} == counts
    # The metrics are the episode's own series (the reset state's included, which the series
    # leaves out): the same means the run's report holds.
    metrics = {_stamp(m): m.vector for m in messages[topics.METRICS_TOPIC]}
    for status in messages[topics.STEP_TOPIC]:
        values = {kv.key: kv.value for kv in status.status[0].values}
        step, episode = int(values["step"]), int(values["episode"])
        vector = metrics[_stamp(status)]
        assert not math.isnan(vector.x)  # a warm start: the road is never empty here
        if step > 0:
            record = live_run.report["episodes"][episode]
            assert vector.x == record["speed_series"][step - 1]
            assert vector.y == record["fuel_series"][step - 1]
    checked = 0
    for slot in range(topics.N_SLOTS):
        poses = {_stamp(m): m for m in messages[topics.pose_topic(slot)]}
        for msg in messages[topics.odom_topic(slot)]:
            box = [b for b in frames[_stamp(msg)].boxes if b.slot == slot]
            if not msg.child_frame_id:
                assert box == [] and _stamp(msg) not in poses
                continue
            (box,) = box
            position, orientation = msg.pose.pose.position, msg.pose.pose.orientation
            assert box.vehicle_id == msg.child_frame_id
            assert box.front() == pytest.approx((position.x, position.y), abs=1e-9)
            assert (box.qz, box.qw) == (orientation.z, orientation.w)
            assert box.role != scene.HUMAN
            pose = poses[_stamp(msg)].pose
            assert (pose.position.x, pose.position.y) == (position.x, position.y)
            checked += 1
    assert checked > 100


@pytest.mark.ros
@pytest.mark.sumo
def test_render_writes_one_frame_per_state_drawn_where_the_bag_puts_them(
    live_run: LiveRun, tmp_path: Path, capsys,
) -> None:
    from PIL import Image

    from bags import cli as bag_cli
    from viz.render import PALETTE, View, draw_frame, draw_road, read_episode

    gif, still = tmp_path / "episode1.gif", tmp_path / "still.png"
    assert bag_cli.main(["render", str(live_run.bag), "--episode", "1", "--out", str(gif),
                         "--still", str(still)]) == 0
    assert "41 frames" in capsys.readouterr().out
    messages = _independent_read(live_run.bag)
    values = [dict((kv.key, kv.value) for kv in m.status[0].values)
              for m in messages[topics.STEP_TOPIC]]
    statuses = [m for m, v in zip(messages[topics.STEP_TOPIC], values, strict=True)
                if v["episode"] == "1" and int(v["step"]) >= 0]  # from step 0: not the warm-up
    with Image.open(gif) as animation:
        assert animation.n_frames == len(statuses) == 41
        assert animation.info["duration"] == 100
    assert Image.open(still).size == (720, 816)
    # Positions drawn equal the bag's: every slot box's front, mapped back from the pixels the
    # frame drew, is the slot's odometry of that state (read independently).
    episode = read_episode(live_run.bag, 1)
    view = View.of_road(episode.road)
    background = draw_road(episode.road, view)
    odom = {(_stamp(m), m.child_frame_id): m for slot in range(topics.N_SLOTS)
            for m in messages[topics.odom_topic(slot)] if m.child_frame_id}
    assert [s.stamp_ns for s in episode.states] == [_stamp(m) for m in statuses]
    compared = 0
    with Image.open(gif) as animation:
        for k, state in enumerate(episode.states):
            drawing = draw_frame(background, view, state, k, len(episode.states),
                                 episode.collisions[k], episode.step_length_s)
            animation.seek(k)
            frame = animation.convert("RGB")
            for box in state.boxes:
                corners = [view.to_world(*p) for p in drawing.polygons[box.vehicle_id]]
                front = ((corners[0][0] + corners[1][0]) / 2, (corners[0][1] + corners[1][1]) / 2)
                if box.slot >= 0:
                    msg = odom[(state.stamp_ns, box.vehicle_id)]
                    assert front == pytest.approx(
                        (msg.pose.pose.position.x, msg.pose.pose.position.y), abs=1e-9)
                    compared += 1
            # The GIF keeps the palette exactly: its frame is the drawing, pixel for pixel.
            assert frame.tobytes() == drawing.image.tobytes()
    assert compared > 50
    colours = Image.open(gif).convert("RGB").getcolors(maxcolors=1 << 16)
    assert colours is not None and {rgb for _, rgb in colours} <= set(PALETTE)
    # The same episode as H.264: one video frame per state, at 10 frames/s.
    import imageio_ffmpeg

    mp4 = tmp_path / "episode1.mp4"
    assert bag_cli.main(["render", str(live_run.bag), "--episode", "1", "--out", str(mp4)]) == 0
    reader = imageio_ffmpeg.read_frames(str(mp4))
    meta = next(reader)
    assert meta["size"] == (720, 816) and meta["fps"] == 10.0
    assert sum(1 for _ in reader) == 41


@pytest.mark.ros
@pytest.mark.sumo
def test_a_lean_bag_has_the_contract_topics_only_and_cannot_be_animated(
    tmp_path: Path, capsys,
) -> None:
    from bags import cli as bag_cli
    from bags.decode import read_bag_episodes

    bag, domain = tmp_path / "lean", fresh_domain_id()
    argv = launch_argv("--episodes", "1", "--seed", "5", "--policy", "accelerate",
                       "--set", "episode_steps=20", "--record", str(bag), "--no-markers",
                       "--run-dir", str(tmp_path / "run"), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=240) == 0
    assert set(_independent_read(bag)) == {spec.name for spec in topics.contract_topics()}
    assert [e.length for e in read_bag_episodes(bag)] == [20]
    assert bag_cli.main(["render", str(bag), "--out", str(tmp_path / "a.gif")]) == 1
    assert f"has no {topics.ROAD_TOPIC}" in capsys.readouterr().err
