"""Faults a new user hit with bags, the recorder and the bridge, each with its clear message.

- Ctrl-C twice during a recording keeps the bag whole (``metadata.yaml`` written, the bag reads);
- ``cav-bag recover`` redoes a recovery taken from an earlier state of its source (a recording
  still written then), and warns when the source looks still being written;
- ``cav-bag render`` checks ``--out`` and ``--still`` before drawing anything, and says when
  the episode it draws is incomplete;
- ``cav-bag info --set`` refuses names that are no configuration value;
- a bag with a ``metadata.yaml`` whose ``.mcap`` was cut short points at ``cav-bag recover``;
- ``cav-bridge`` alone says what it waits for, at once and then periodically.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from msgs_schema import scene, topics
from msgs_schema.records import StepStatus
from msgs_schema.topics import TopicSpec
from sim_bridge.bags import LOCK_NAME, TYPESTORE, BagWriter, recover_bag
from tests.ros_helpers import fresh_domain_id, process_group, ros_env

REPO = Path(__file__).resolve().parents[1]
STEP_NS = 100_000_000
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]


def _bag_messages(bag: Path) -> list[tuple[str, int, bytes]]:
    with Reader(bag) as reader:
        return [(c.topic, stamp, bytes(raw)) for c, stamp, raw in reader.messages()]


# ------------------------------------------------------------------ a small renderable bag
@pytest.fixture(scope="module")
def run_json() -> str:
    """The run description of the default scenario (what the bridge latches on the spec topic)."""
    from bags.decode import default_scenario_spec
    from cav_core.spec import RunDescription
    from sim_bridge.config import EnvConfig

    config = EnvConfig()
    return RunDescription("faults", default_scenario_spec(), config.as_dict()).to_json()


def write_render_bag(bag: Path, run_json: str, states: int, ends: bool) -> None:
    """A bag with the spec, the road, and ``states`` states of episode 0 (step status and
    markers); the last one terminates the episode if ``ends``."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from msgs_schema.codec import VehicleMarkers, encode_road_markers, encode_step_status

    specs = (
        TopicSpec(topics.SPEC_TOPIC, "std_msgs/msg/String"),
        TopicSpec(topics.ROAD_TOPIC, "visualization_msgs/msg/MarkerArray"),
        TopicSpec(topics.MARKERS_TOPIC, "visualization_msgs/msg/MarkerArray"),
        TopicSpec(topics.STEP_TOPIC, "diagnostic_msgs/msg/DiagnosticArray"),
    )
    road = scene.RoadGeometry(
        (scene.Lane("a_0", ((-50.0, -1.6), (-8.0, -1.6)), 3.2),
         scene.Lane("b_0", ((8.0, 1.6), (50.0, 1.6)), 3.2)),
        (((-8.0, 0.0), (-8.0, -3.2)),),
        ((-8.0, -8.0), (8.0, -8.0), (8.0, 8.0), (-8.0, 8.0)),
    )
    markers = VehicleMarkers()
    writer = BagWriter(bag, specs)
    writer.write(topics.SPEC_TOPIC, 1, serialize_message(String(data=run_json)))
    writer.write(topics.ROAD_TOPIC, 2, serialize_message(encode_road_markers(road, 0)))
    n = topics.N_SLOTS
    for step in range(states):
        stamp = topics.step_stamp_ns(step, 0.1)
        last = ends and step == states - 1
        status = StepStatus(
            stamp_ns=stamp, episode=0, seed=3, step=step, reward=0.0, collisions=0,
            terminated=last, truncated=False, run_done=last,
            vehicles=("v0",) + (None,) * (n - 1), applied=(-1,) * n, fallback=(False,) * n,
        )
        box = scene.box_from_front("v0/0", 0, scene.CAV, (-40.0 + 2.0 * step, -1.6), 0.0, 1.0,
                                   5.0, 1.8, 5.0)
        writer.write(topics.MARKERS_TOPIC, 10 + 2 * step,
                     serialize_message(markers.encode(stamp, [box])))
        writer.write(topics.STEP_TOPIC, 11 + 2 * step,
                     serialize_message(encode_step_status(status)))
    writer.close()


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory, run_json: str) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("render-bags")
    made = {"whole": folder / "whole", "cut": folder / "cut"}
    write_render_bag(made["whole"], run_json, states=6, ends=True)
    write_render_bag(made["cut"], run_json, states=6, ends=False)
    return made


# ------------------------------------------------------------------ 12: unwritable outputs
def test_render_checks_out_and_still_before_drawing_anything(
    tmp_path: Path, bags: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from bags.cli import main

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    bad = blocker / "sub" / "x.gif"
    assert main(["render", str(bags["whole"]), "--out", str(bad)]) == 1
    err = capsys.readouterr().err
    assert f"--out {bad}" in err and "cannot be written" in err and "Traceback" not in err

    folder = tmp_path / "a-folder.gif"
    folder.mkdir()
    assert main(["render", str(bags["whole"]), "--out", str(folder)]) == 1
    assert f"--out {folder}: is a folder" in capsys.readouterr().err

    gif = tmp_path / "good.gif"
    bad_still = blocker / "still.png"
    assert main(["render", str(bags["whole"]), "--out", str(gif), "--still",
                 str(bad_still)]) == 1
    err = capsys.readouterr().err
    assert f"--still {bad_still}" in err and "cannot be written" in err
    assert not gif.exists()  # refused before the animation was drawn
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "a-folder.gif"]

    # Writable outputs (their folders created) render as before.
    still = tmp_path / "new" / "still.png"
    assert main(["render", str(bags["whole"]), "--out", str(gif), "--still", str(still)]) == 0
    assert gif.stat().st_size > 0 and still.stat().st_size > 0


# ------------------------------------------------------------------ 14: incomplete episode
def test_render_says_when_the_episode_is_incomplete(
    tmp_path: Path, bags: dict[str, Path], capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    from bags.cli import main

    with caplog.at_level(logging.WARNING):
        assert main(["render", str(bags["cut"]), "--out", str(tmp_path / "cut.gif")]) == 0
    out = capsys.readouterr().out
    assert "6 frames (INCOMPLETE: last state step 5)" in out
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("episode 0 is incomplete" in m and "ends at step 5" in m and "6 state(s)" in m
               for m in warned), warned

    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert main(["render", str(bags["whole"]), "--out", str(tmp_path / "whole.gif")]) == 0
    assert "6 frames (terminated at step 5)" in capsys.readouterr().out
    assert not [r for r in caplog.records if "incomplete" in r.getMessage()]


# ------------------------------------------------------------------ 14: info --set unknown
def test_info_refuses_unknown_set_names(
    bags: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from bags.cli import _overrides, main

    # The bag carries a spec, so nothing but the name check can refuse this.
    assert main(["info", str(bags["whole"]), "--set", "no_such_value=1"]) == 1
    err = capsys.readouterr().err
    assert "--set" in err and "no_such_value" in err and "unknown" in err
    assert main(["info", str(bags["whole"])]) == 0
    capsys.readouterr()
    assert _overrides(["density=150", "episode_steps=20"]) == {
        "density": 150, "episode_steps": 20
    }


# ------------------------------------------------------------------ 14: truncated bag
def test_a_truncated_bag_with_metadata_points_at_recover(
    tmp_path: Path, bags: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from bags.cli import main

    bag = tmp_path / "truncated"
    shutil.copytree(bags["whole"], bag)
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-100])
    for argv in (["info", str(bag)], ["render", str(bag), "--out", str(tmp_path / "t.gif")]):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert "looks truncated" in err and f"cav-bag recover {bag}" in err, err
        assert "Traceback" not in err
    # ... and the pointer is right: the recovered bag renders.
    assert main(["recover", str(bag)]) == 0
    assert main(["render", f"{bag}-recovered", "--out", str(tmp_path / "r.gif")]) == 0


# ------------------------------------------------------------------ 5: stale recovery
WRITER = """
import sys
from pathlib import Path
from msgs_schema.topics import TopicSpec
from sim_bridge.bags import TYPESTORE, BagWriter
writer = BagWriter(Path(sys.argv[1]), (TopicSpec("/stamp", "builtin_interfaces/msg/Time"),),
                   flush_interval_s=1e9, lock=True)
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]
k = 0
for line in sys.stdin:
    for _ in range(int(line)):
        data = TYPESTORE.serialize_cdr(Time(sec=k, nanosec=0), "builtin_interfaces/msg/Time")
        writer.write("/stamp", 10**12 + k * 10**8, bytes(data))
        k += 1
    writer.flush()
    print(k, flush=True)
"""


def test_recovery_taken_while_recording_is_redone_after_the_recorder_died(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bags.cli import main

    bag = tmp_path / "live"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(bag)], cwd=REPO,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write("40\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "40"
        assert (bag / LOCK_NAME).exists()

        early = recover_bag(bag)  # taken while the writer is alive
        assert early.messages == 40 and not early.already
        assert len(early.warnings) == 1
        assert "may still be being recorded" in early.warnings[0]
        assert f"process {proc.pid}" in early.warnings[0]

        proc.stdin.write("60\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "100"
    finally:
        proc.kill()  # the recorder killed: the lock stays, with a dead process id
        proc.wait(timeout=30)
    assert (bag / LOCK_NAME).exists() and not (bag / "metadata.yaml").exists()

    assert main(["recover", str(bag)]) == 0
    captured = capsys.readouterr()
    assert "recovered 100 messages" in captured.out
    assert "replacing a stale recovery" in captured.out and "(40 messages)" in captured.out
    assert "warning" not in captured.err  # its writer is dead: nothing to warn about
    recovered = _bag_messages(Path(f"{bag}-recovered"))
    assert [stamp for _, stamp, _ in recovered] == [10**12 + k * 10**8 for k in range(100)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live", "live-recovered"]

    again = recover_bag(bag)  # same source state: left as it is
    assert again.already and again.messages == 100 and again.warnings == ()


def test_recovery_warns_when_a_bag_without_lock_is_being_written(tmp_path: Path) -> None:
    bag = tmp_path / "growing"
    writer = BagWriter(bag, (TopicSpec("/stamp", "builtin_interfaces/msg/Time"),),
                       flush_interval_s=1e9)
    try:
        for k in range(30):
            writer.write("/stamp", 10**12 + k * STEP_NS, bytes(
                TYPESTORE.serialize_cdr(Time(sec=k, nanosec=0), "builtin_interfaces/msg/Time")))
        writer.flush()
        assert not (bag / LOCK_NAME).exists()
        report = recover_bag(bag)
    finally:
        writer.close()
    assert report.messages == 30
    assert len(report.warnings) == 1 and "may still be being recorded" in report.warnings[0]
    assert "no metadata.yaml" in report.warnings[0] or "changed while" in report.warnings[0]
    # The closed bag is another state of the source: the recovery is redone, with no warning.
    redone = recover_bag(bag)
    assert not redone.already and redone.replaced == 30 and redone.warnings == ()


# ------------------------------------------------------------------ 3: Ctrl-C twice
FAKE_BRIDGE = """
import time
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from msgs_schema import topics
from msgs_schema.ros_types import QOS
rclpy.init()
node = rclpy.create_node("fake_bridge")
clock = node.create_publisher(Clock, topics.CLOCK_TOPIC, QOS)
step = node.create_publisher(DiagnosticArray, topics.STEP_TOPIC, QOS)  # the bridge is alive
k = 0
while True:
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = divmod(k * 10_000_000, 1_000_000_000)
    clock.publish(msg)
    k += 1
    time.sleep(0.002)
"""


@pytest.mark.ros
def test_sigint_twice_during_a_recording_keeps_the_bag_whole(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    env = ros_env(fresh_domain_id())
    recorder = [sys.executable, "-m", "sim_bridge.recorder_node", "--ros-args",
                "-p", f"output:={bag}"]
    with process_group([sys.executable, "-c", FAKE_BRIDGE], env, cwd=REPO), \
            process_group(recorder, env, cwd=REPO, stderr=subprocess.PIPE) as proc:
        deadline = time.monotonic() + 90
        while not ((mcap := next(bag.glob("*.mcap"), None)) is not None
                   and mcap.stat().st_size > 20_000):  # recording for a while
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the recorder recorded nothing"
            time.sleep(0.1)
        assert (bag / LOCK_NAME).exists()
        os.kill(proc.pid, signal.SIGINT)
        for _ in range(40):  # and again, quickly, while it stops and closes the bag
            time.sleep(0.005)
            if proc.poll() is not None:
                break
            os.kill(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=60)
        err = proc.stderr.read().decode() if proc.stderr else ""
    assert code == 0, err
    assert "Traceback" not in err, err
    assert (bag / "metadata.yaml").exists(), err
    assert not (bag / LOCK_NAME).exists()
    messages = _bag_messages(bag)
    assert len(messages) > 100 and {t for t, _, _ in messages} == {topics.CLOCK_TOPIC}


# ------------------------------------------------------------------ 14: a lone bridge
@pytest.mark.ros
@pytest.mark.sumo
def test_a_lone_bridge_says_what_it_waits_for(tmp_path: Path) -> None:
    domain = fresh_domain_id()
    argv = [sys.executable, "-m", "sim_bridge.bridge_node", "--ros-args",
            "-p", "start_timeout_s:=6.0", "-p", "wait_report_s:=1.0"]
    with process_group(argv, ros_env(domain), cwd=REPO, stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE) as proc:
        out, err = proc.communicate(timeout=180)  # does not hang
    text = err.decode()
    lines = [line for line in text.splitlines() if line.startswith("cav-bridge:")]
    assert proc.returncode == 1, text
    assert lines and lines[0].startswith(
        f"cav-bridge: waiting for 8 CAV node(s) on ROS_DOMAIN_ID={domain}"), text
    still = [line for line in lines if "still waiting after" in line]
    assert len(still) >= 2, text  # periodically, what is still missing
    assert all("8 of 8 CAV node(s)" in line and "0, 1, 2, 3, 4, 5, 6, 7" in line
               for line in still), text
    assert "within 6 s; still missing: 8 of 8 CAV node(s)" in text
    assert b'"event": "error"' in out
