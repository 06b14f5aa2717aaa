"""The decentralised stack as real processes: bridge, 8 CAV nodes, recorder, over Fast DDS.

Every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a domain id of its test's
own, and is killed at the end of its test whatever happened.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
import yaml

from bags import cli as bag_cli
from bags.decode import read_bag_episodes
from cav_core.impairment import Impairment
from cav_nodes.policies import TeamPolicy
from msgs_schema import topics
from sim_bridge.bags import recover_bag
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from sim_bridge.scenario import generate
from stack.launch import build_children
from tests.ros_helpers import (
    PATIENT,
    fresh_domain_id,
    launch_argv,
    pid_alive,
    process_group,
    replay_in_process,
    ros_env,
    wait_for_line,
)
from training.rollout import collect_episode

pytestmark = [pytest.mark.ros, pytest.mark.sumo]
PIPE = subprocess.PIPE


def test_lockstep_stack_equals_the_environment_and_records_a_bag(tmp_path: Path, capsys) -> None:
    """Same seeds and policy (the seeded GRU network, so hidden state and last actions matter)
    through the ROS stack and in process: identical trajectories and metrics; the bag opens with
    the independent mcap reader, carries every contract topic and decodes into the episodes the
    environment produced."""
    bag, out, run_dir = tmp_path / "bag", tmp_path / "out.json", tmp_path / "run"
    domain = fresh_domain_id()
    argv = launch_argv(*PATIENT, "--episodes", "2", "--seed", "31", "--policy", "untrained",
                       "--record", str(bag), "--json", str(out), "--run-dir", str(run_dir),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    report = json.loads(out.read_text())
    assert [e["seed"] for e in report["episodes"]] == [31, 32]
    assert all(e["fallback_steps"] == 0 for e in report["episodes"])

    env = IntersectionEnv(EnvConfig())
    try:
        reference = replay_in_process(report, env, TeamPolicy.build("untrained"))
    finally:
        env.close()

    decoded = read_bag_episodes(bag)
    assert [e.seed for e in decoded] == [31, 32]
    for got, want in zip(decoded, reference, strict=True):
        assert got.equals(want) == []
        assert got.truncated and not got.terminated and got.length == 200

    # The independent reader: mcap + mcap-ros2-support.
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    with (bag / "bag.mcap").open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        chunk_compressions = {c.compression for c in reader.get_summary().chunk_indexes}
        for _, channel, _, msg in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/cav_0/odom":
                assert msg.header.frame_id == "junction"
    # The contract's topics, and what a viewer draws (the recorder's markers are on by default).
    assert set(counts) == {spec.name for spec in topics.contract_topics() + topics.viz_topics()}
    assert counts["/intersection/road"] == 1 and counts["/intersection/markers"] == 2 * 201
    assert counts["/intersection/step"] == 2 * 201 and counts["/cav_5/front_gap"] == 2 * 201
    assert chunk_compressions == {"zstd"}
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["storage_identifier"] == "mcap"
    assert metadata["message_count"] == sum(counts.values())
    assert bag_cli.main(["info", str(bag)]) == 0
    assert "2 complete episode(s)" in capsys.readouterr().out


def test_killed_cav_node_is_covered_by_the_fallback_and_respawned(tmp_path: Path) -> None:
    """Without any flag: SIGKILL a CAV node mid-run; the fallback drives its slot, the launcher
    respawns, configures and activates it again, and the run completes with exit 0."""
    out, run_dir = tmp_path / "out.json", tmp_path / "run"
    domain = fresh_domain_id()
    # A long episode: the bridge does not wait for a respawned node, so the episode must outlast
    # the respawn's cold start and its configure/activate round trips. On a fresh CI clone that
    # took more than the 160 steps (about 5 s) a default episode has left after step 40.
    steps = 1000
    argv = launch_argv("--episodes", "1", "--seed", "4", "--policy", "keep",
                       "--set", f"episode_steps={steps}",
                       "--json", str(out), "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        wait_for_line(proc.stderr, "step  40", timeout_s=180)
        pids = json.loads((run_dir / "pids.json").read_text())
        victim = pids["cav_2"]
        import os

        os.kill(victim, signal.SIGKILL)
        rest = proc.stderr.read()
        assert proc.wait(timeout=240) == 0, rest
    report = json.loads(out.read_text())
    episode = report["episodes"][0]
    assert report["status"] == "complete" and episode["steps"] == steps
    assert report["restarts"] == {"cav_2": 1}
    assert report["fallback_steps"] == episode["fallback_steps"]
    # Covered from the next step, then rejoined before the episode's end (killed at step 40 or
    # later). How soon it rejoins is the respawn's start-up time, which is the machine's.
    assert 1 <= episode["fallback_steps"] < steps - 40
    assert episode["late_commands"] == episode["fallback_steps"]
    log = (run_dir / "logs" / "cav_2.log").read_text()
    assert log.count("slot 2: policy keep") == 2 and log.count("]: active") == 2
    assert "exiting after" in log


def test_launcher_fails_when_a_node_dies_with_no_restart(tmp_path: Path) -> None:
    run_dir, out = tmp_path / "run", tmp_path / "out.json"
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "1", "--seed", "4", "--policy", "keep", "--no-restart",
                       "--json", str(out), "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        wait_for_line(proc.stderr, "step  20", timeout_s=180)
        pids = json.loads((run_dir / "pids.json").read_text())
        import os

        os.kill(pids["cav_5"], signal.SIGKILL)
        rest = proc.stderr.read()
        assert proc.wait(timeout=120) != 0
    assert "cav_5 exited with -9" in rest and "stopping the run" in rest
    assert not any(pid_alive(pid) for pid in pids.values())
    assert json.loads(out.read_text())["status"] == "failed"


def test_malformed_and_stale_commands_are_rejected_and_counted(tmp_path: Path) -> None:
    """A misbehaving node answers slots 0-3 with NaN, a non-level, a stale stamp and a wrong
    vehicle; nothing of it reaches SUMO, each is counted by reason and the slots fall back."""
    domain = fresh_domain_id()
    env = ros_env(domain)
    results = tmp_path / "bridge.json"
    bridge_argv = [
        sys.executable, "-m", "sim_bridge.bridge_node", "--ros-args",
        "-p", "episodes:=1", "-p", "seed:=2", "-p", "expected_cav_nodes:=4",
        "-p", "command_deadline_s:=0.2", "-p", f"results_path:='{results}'",
        "-p", "config_json:='{\"episode_steps\": 25}'",
    ]
    bad_argv = [sys.executable, str(Path(__file__).parent / "bad_cav_node.py")]
    with process_group(bad_argv, env), process_group(bridge_argv, env, stdout=PIPE) as bridge:
        assert bridge.wait(timeout=180) == 0
    summary = json.loads(results.read_text())
    rejections = summary["rejections"]
    assert rejections.get("level", 0) >= 2  # NaN (slot 0) and 0.7 m/s^2 (slot 1), every step
    assert rejections.get("stale", 0) >= 1 and rejections.get("vehicle", 0) >= 1
    assert summary["invalid_commands"] == sum(rejections.values())
    episode = summary["episodes"][0]
    assert episode["steps"] == 25
    assert episode["fallback_steps"] >= episode["invalid_commands"] - rejections.get("stale", 0)
    assert np.isfinite(episode["avg_speed_mps"])


def test_the_bridge_waits_for_the_nodes_own_side_of_the_matching(tmp_path: Path) -> None:
    """A node whose endpoints the bridge sees matched but which never reports its own side (its
    command publisher may not yet reach the bridge) keeps the first step from being taken: the
    bridge gives up at ``start_timeout_s`` naming those slots, and nothing else as missing."""
    domain = fresh_domain_id()
    env = ros_env(domain)
    bridge_argv = [
        sys.executable, "-m", "sim_bridge.bridge_node", "--ros-args",
        "-p", "episodes:=1", "-p", "seed:=2", "-p", "expected_cav_nodes:=4",
        "-p", "start_timeout_s:=12.0", "-p", f"results_path:='{tmp_path / 'bridge.json'}'",
    ]
    bad_argv = [sys.executable, str(Path(__file__).parent / "bad_cav_node.py"), "--silent-wiring"]
    with process_group(bad_argv, env), \
            process_group(bridge_argv, env, stdout=PIPE, stderr=PIPE, text=True) as bridge:
        _, err = bridge.communicate(timeout=120)
    assert bridge.returncode == 1
    last = [line for line in err.splitlines() if "still missing" in line][-1]
    missing = last.split("still missing: ", 1)[1]
    assert missing.startswith("the node side of 4 of 4 CAV node(s) (slot(s) 0, 1, 2, 3:")
    assert "subscribers of" not in missing and "command publisher" not in missing
    assert ";" not in missing  # the only thing missing


def _steps_printed(stream) -> int:
    """How many more progress lines ``stream`` holds now (its writer is stopped: read it to empty,
    without blocking, then make it blocking again)."""
    time.sleep(0.2)  # the stopped writer's last line reaches the pipe
    fd = stream.fileno()
    os.set_blocking(fd, False)
    count = 0
    try:
        while line := stream.readline():
            count += b'"progress"' in line
    finally:
        os.set_blocking(fd, True)
    return count


def test_bridge_death_leaves_nodes_exiting_cleanly_and_a_killed_recorder_a_readable_bag(
    tmp_path: Path,
) -> None:
    domain = fresh_domain_id()
    env = ros_env(domain)
    bag = tmp_path / "bag"
    args = Namespace(
        record=bag, policy="keep", epsilon=0.0, sample=False, network_seed=0, overrides={},
        foxglove=None, foxglove_host="127.0.0.1", no_markers=False,
        impairment=Impairment(seed=8), split_hosts=False,
        episodes=2,
        seed=8, density=150.0, mode="lockstep", sumo_output=None, deadline=1.0,
    )
    config = EnvConfig()
    spec = spec_for(config, generate(config.scenario))
    children = build_children(args, tmp_path / "run", spec, "run-under-test")
    for child in children:  # no launcher here: the nodes bring themselves up, the bridge starts
        child.argv = [a.replace("autostart:=false", "autostart:=true")
                      .replace("wait_for_start:=true", "wait_for_start:=false")
                      for a in child.argv]
    bridge = children[-1]
    bridge.argv += ["-p", "progress_every:=1"]  # a line per step: the test knows what was sent
    try:
        for child in children:
            child.start(env)
        wait_for_line(bridge.proc.stdout, '"step": 100', timeout_s=180)
        # Freeze the bridge, let the recorder drain what it was sent (it flushes between messages
        # too), then kill it mid-run: the bag is open, its summary unwritten.
        bridge.proc.send_signal(signal.SIGSTOP)
        last_sent = 100 + _steps_printed(bridge.proc.stdout)
        bag_file = next(bag.glob("*.mcap"))
        size, quiet_since = -1, time.monotonic()
        drain_deadline = time.monotonic() + 3.5  # within the recorder's 5 s bridge timeout
        while time.monotonic() < drain_deadline and time.monotonic() - quiet_since < 1.0:
            time.sleep(0.05)
            if bag_file.stat().st_size != size:
                size, quiet_since = bag_file.stat().st_size, time.monotonic()
        children[0].proc.send_signal(signal.SIGKILL)
        children[0].proc.wait(timeout=10)
        bridge.proc.send_signal(signal.SIGCONT)
        wait_for_line(bridge.proc.stdout, '"step": 160', timeout_s=60)
        bridge.proc.send_signal(signal.SIGKILL)
        bridge.proc.wait(timeout=10)
        nodes = [c for c in children if c.name.startswith("cav_")]
        deadline = time.monotonic() + 60
        while any(c.alive() for c in nodes) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert [c.proc.returncode for c in nodes] == [0] * 8
        for child in nodes:
            assert "bridge gone: exiting after" in child.log_path.read_text()
    finally:
        for child in children:
            child.signal(signal.SIGKILL)
            if child.proc is not None:
                child.proc.wait()
            if child.log is not None:
                child.log.close()

    assert not (bag / "metadata.yaml").exists()  # really killed: no summary was written
    report = recover_bag(bag)
    recovered = report.recovered
    assert (recovered / "metadata.yaml").exists()
    from mcap.reader import make_reader

    steps = 0
    with next(recovered.glob("*.mcap")).open("rb") as f:
        topics_seen = set()
        for _, channel, _message in make_reader(f).iter_messages():
            topics_seen.add(channel.topic)
            steps += channel.topic == topics.STEP_TOPIC
    assert topics_seen == {spec.name for spec in topics.contract_topics() + topics.viz_topics()}
    # Every state the bridge had sent before it froze is there: states 0..last_sent, and perhaps
    # the one it published but had not yet printed.
    assert last_sent + 1 <= steps <= last_sent + 2
    episodes = read_bag_episodes(recovered)
    assert episodes == []  # the only episode was cut short, so none is complete


def test_realtime_mode_paces_steps_by_the_clock_and_accounts_for_every_command(
    tmp_path: Path,
) -> None:
    """Real time: the bridge steps on a 10 Hz schedule with whatever has arrived. What must hold
    whatever the machine's load: it never runs ahead of the clock, every occupied slot-step is
    either a node's command or counted on the fallback, and a deadline miss is counted as one."""
    out, run_dir = tmp_path / "out.json", tmp_path / "run"
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "1", "--seed", "3", "--policy", "keep", "--mode",
                       "realtime", "--set", "episode_steps=40", "--json", str(out),
                       "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=240) == 0
    report = json.loads(out.read_text())
    episode = report["episodes"][0]
    assert report["mode"] == "realtime" and episode["steps"] == 40
    results = json.loads((run_dir / "bridge_results.json").read_text())
    assert len(results["step_wall_s"]) == 40
    # The loop waits for each tick: 40 steps can never take less than 39 periods.
    assert sum(results["step_wall_s"]) >= 39 * 0.1
    assert 0 <= results["deadline_misses"] <= 40
    slow_steps = sum(1 for wall in results["step_wall_s"] if wall > 2 * 0.1)
    assert results["deadline_misses"] >= slow_steps  # a step longer than 2 periods missed one
    stale = results["rejections"].get("stale", 0)
    assert results["fallback_steps"] == results["late_commands"] + (
        results["invalid_commands"] - stale
    )


def test_train_from_a_tiny_recorded_bag_and_drive_the_nodes_with_the_checkpoint(
    tmp_path: Path,
) -> None:
    """One round of the loop (cav-round): epsilon-greedy nodes record a bag, the trainer learns
    from it (a broken bag beside it is named and skipped), and the new checkpoint drives the
    nodes."""
    from training.round import main as round_main
    from training.train import main as train_main

    bags, out = tmp_path / "bags", tmp_path / "train"
    domain = fresh_domain_id()
    (bags / "broken").mkdir(parents=True)
    (bags / "broken" / "metadata.yaml").write_text("not: a bag\n")
    assert round_main(["--policy", "untrained", "--epsilon", "0.5", "--episodes", "1",
                       "--seed", "12", "--bags", str(bags), "--out", str(out), "--steps", "600",
                       "--batch-size", "2", "--domain-id", str(domain),
                       "--set", "episode_steps=40"]) == 0
    checkpoint = out / "checkpoints" / "last"
    assert json.loads((checkpoint / "meta.json").read_text())["steps"] == 40
    report = tmp_path / "drive.json"
    drive = launch_argv(*PATIENT, "--episodes", "1", "--seed", "13", "--policy", str(checkpoint),
                        "--set", "episode_steps=30", "--json", str(report),
                        "--run-dir", str(tmp_path / "r2"), "--domain-id", str(domain))
    with process_group(drive, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    episode = json.loads(report.read_text())["episodes"][0]
    assert episode["steps"] == 30 and episode["fallback_steps"] == 0
    assert "checkpoint:" in (tmp_path / "r2" / "logs" / "cav_0.log").read_text()
    assert train_main(["--source", "bags", "--bags", str(bags), "--steps", "200",
                       "--out", str(tmp_path / "t2"), "--strict"]) == 1


_BLOCK_ROS = r"""
import importlib.abc, pickle, sys
BLOCKED = ("rclpy", "rosidl_runtime_py", "rpyutils", "nav_msgs", "geometry_msgs", "sensor_msgs",
           "std_msgs", "diagnostic_msgs", "rosgraph_msgs", "builtin_interfaces", "lifecycle_msgs")
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked: no ROS installation here")
        return None
sys.meta_path.insert(0, Block())
try:
    import rclpy  # noqa: F401
except ImportError:
    pass
else:
    raise SystemExit("rclpy imported although blocked")
from bags.decode import read_bag_episodes
episodes = read_bag_episodes(sys.argv[1])
assert not any(m.split(".")[0] in BLOCKED for m in sys.modules), "a ROS module was imported"
with open(sys.argv[2], "wb") as f:
    pickle.dump(episodes, f)
"""


def test_bag_without_the_shield_decodes_with_its_own_spec_and_trains_with_those_masks(
    tmp_path: Path, capsys
) -> None:
    """A round recorded with ``--set road_side=none``: the bag carries its spec, so it
    decodes (also where rclpy cannot be imported) into exactly the in-process environment's
    observations and masks under that configuration, whatever the reader's defaults; training on
    it uses those masks and stores that spec; a contradicting ``--set`` is refused."""
    import pickle

    from training.config import TrainConfig
    from training.train import load_bags
    from training.train import main as train_main

    bags = tmp_path / "bags"
    bag, run_dir = bags / "noshield", tmp_path / "run"
    domain = fresh_domain_id()
    argv = launch_argv(*PATIENT, "--episodes", "1", "--seed", "41", "--policy", "untrained",
                       "--epsilon", "0.3", "--set", "road_side=none",
                       "--record", str(bag), "--run-dir", str(run_dir),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0

    env = IntersectionEnv(EnvConfig.from_kwargs(road_side="none"))
    try:
        reference = collect_episode(env, TeamPolicy.build("untrained", epsilon=0.3), 41)
    finally:
        env.close()
    decoded = read_bag_episodes(bag)  # no spec given: the bag's own is used
    assert len(decoded) == 1 and decoded[0].equals(reference) == []

    # The same decode in a process where importing rclpy (or any ROS message package) fails.
    out = tmp_path / "episodes.pkl"
    subprocess.run([sys.executable, "-c", _BLOCK_ROS, str(bag), str(out)], check=True)
    with out.open("rb") as f:
        assert pickle.load(f)[0].equals(reference) == []

    episodes, spec, _ = load_bags(TrainConfig(source="bags", bags=str(bags),
                                           env={"road_side": "none"}))
    assert spec.stop_margin_m is None and episodes[0].equals(reference) == []
    run = tmp_path / "train"
    assert train_main(["--source", "bags", "--bags", str(bags), "--steps", "200",
                       "--batch-size", "1", "--out", str(run)]) == 0
    meta = json.loads((run / "checkpoints" / "last" / "meta.json").read_text())
    assert meta["spec"]["stop_margin_m"] is None
    # The run folder records the configuration the data was recorded with, not the command
    # line's defaults (road_side=zones there).
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["env"]["road_side"] == "none"
    assert recorded["env"]["scenario"]["density_veh_h_lane"] == 150.0
    # A bag run resumes exactly too: stopped after 2 updates, continued, it ends as the
    # uninterrupted one.
    import training.run as run_module

    original_log = run_module.Run.log

    def stop_after_two(self, row):  # type: ignore[no-untyped-def]
        original_log(self, row)
        if self.metrics_rows >= 2 and not self.config.resume:
            self.stop.requested = True

    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    four_updates = ["--source", "bags", "--bags", str(bags), "--steps", "800", "--batch-size", "1"]
    assert train_main([*four_updates, "--out", str(whole)]) == 0
    run_module.Run.log = stop_after_two  # type: ignore[method-assign]
    try:
        assert train_main([*four_updates, "--out", str(stopped)]) == 130
        assert len((stopped / "metrics.csv").read_text().splitlines()) == 1 + 2
        assert train_main(["--resume", str(stopped)]) == 0
    finally:
        run_module.Run.log = original_log  # type: ignore[method-assign]
    assert _rows_without_wall(stopped) == _rows_without_wall(whole)
    assert len(_rows_without_wall(whole)) == 4
    capsys.readouterr()
    assert train_main(["--source", "bags", "--bags", str(bags), "--steps", "200", "--strict",
                       "--out", str(tmp_path / "t2"), "--set", "road_side=zones"]) == 1
    err = capsys.readouterr().err
    assert "road_side='zones'" in err and "road_side='none'" in err
    assert not (tmp_path / "t2").exists()
    assert bag_cli.main(["info", str(bag)]) == 0
    assert "road side none" in capsys.readouterr().out


def _rows_without_wall(run: Path) -> list[dict[str, str]]:
    import csv

    with (run / "metrics.csv").open(newline="") as handle:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(handle)]


def _broken_checkpoint(folder: Path) -> Path:
    """A copy of the shipped policy whose weights file is cut in half."""
    import shutil

    from cav_nodes.policies import DEFAULT_POLICY_DIR

    shutil.copytree(DEFAULT_POLICY_DIR, folder)
    weights = folder / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    return folder


def test_a_node_that_cannot_configure_fails_the_launch_before_the_first_step(
    tmp_path: Path, capsys
) -> None:
    """The launcher's own check is bypassed (the checkpoint breaks after it), so the CAV nodes
    meet the broken checkpoint in ``configure``: the launch fails naming the node and the file,
    and the bridge never steps."""
    from cav_nodes.policies import DEFAULT_POLICY_DIR
    from stack.launch import parse_args, run_stack, validate

    run_dir = tmp_path / "run"
    domain = fresh_domain_id()
    # The checkpoint the broken one is copied from, so that the launcher's check passes.
    args = parse_args(["--episodes", "1", "--policy", str(DEFAULT_POLICY_DIR), "--domain-id",
                       str(domain), "--run-dir", str(run_dir)])
    spec = validate(args)
    args.policy = str(_broken_checkpoint(tmp_path / "ckpt"))
    os_environ = dict(__import__("os").environ)
    try:
        result = run_stack(args, run_dir, spec)
    finally:
        __import__("os").environ.clear()
        __import__("os").environ.update(os_environ)
    assert result.code != 0 and result.status == "failed"
    message = " ".join(result.failures)
    assert "could not configure" in message and "before the first step" in message
    assert any(f"cav_{slot} could not configure" in message for slot in range(8))
    assert "model.safetensors" in message
    assert not (run_dir / "bridge_results.json").exists()  # no episode was run


def test_a_cav_node_refuses_a_checkpoint_trained_for_another_spec(tmp_path: Path) -> None:
    """A CAV node alone, told the scenario runs without the shield, refuses a policy trained
    with it (``policies/qmix-150``, the paper's observation) in ``configure``, naming the field,
    and exits non-zero. The scenario is otherwise the policy's own (its observation mode), so the
    shield is the one difference."""
    from cav_nodes.policies import policy_needs

    shielded = str(Path(__file__).resolve().parents[1] / "policies" / "qmix-150")
    config = EnvConfig.from_kwargs(road_side="none",
                                   **policy_needs(shielded).scenario_overrides)
    spec = spec_for(config, generate(config.scenario))
    domain = fresh_domain_id()
    argv = [sys.executable, "-m", "cav_nodes.cav_node", "--ros-args", "-p", "slot:=3",
            "-p", f"policy:={shielded}", "-p", f"spec_json:='{spec.to_json()}'"]
    with process_group(argv, ros_env(domain), stdout=PIPE, stderr=subprocess.STDOUT,
                       text=True) as proc:
        output, _ = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "configure failed" in output and "stop_margin_m" in output


def test_a_second_stack_on_the_domain_of_a_running_one_stops_with_a_clear_message(
    tmp_path: Path,
) -> None:
    """Two stacks on one ROS domain used to run together undetected, each accepting the other's
    commands. Now the second one sees the first's run id on the latched spec topic and stops,
    saying why, before any of its nodes acts. The first is still running when the second has
    ended (it is long), and its commands were never mixed with another run's: no invalid
    command, no fallback step. (If the second bridge got as far as publishing its own spec, the
    first stops as well, with the same message: both are the fault being caught.)"""
    domain = fresh_domain_id()
    out = tmp_path / "a.json"
    first = launch_argv("--episodes", "60", "--seed", "1", "--policy", "accelerate",
                        "--json", str(out),
                        "--run-dir", str(tmp_path / "a"), "--domain-id", str(domain))
    second = launch_argv("--episodes", "1", "--seed", "1", "--policy", "accelerate",
                         "--run-dir", str(tmp_path / "b"), "--domain-id", str(domain))
    with process_group(first, ros_env(domain), stderr=PIPE, text=True) as a:
        wait_for_line(a.stderr, "step  20", timeout_s=180)
        with process_group(second, ros_env(domain), stderr=PIPE, text=True) as b:
            _, err_b = b.communicate(timeout=180)
        first_still_running = a.poll() is None
        if first_still_running:
            a.send_signal(signal.SIGINT)
        _, err_a = a.communicate(timeout=120)
    assert b.returncode != 0
    assert "another stack" in err_b and f"ROS_DOMAIN_ID={domain}" in err_b
    if first_still_running:
        assert a.returncode == 130, err_a
    else:
        assert a.returncode != 0 and "another stack" in err_a
    report = json.loads(out.read_text())
    assert report["episodes"], "the first stack finished no episode"
    assert all(e["invalid_commands"] == 0 and e["fallback_steps"] == 0
               for e in report["episodes"])


def test_ctrl_c_stops_at_once_and_keeps_the_finished_episodes(tmp_path: Path) -> None:
    out, run_dir = tmp_path / "out.json", tmp_path / "run"
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "3", "--seed", "6", "--policy", "keep",
                       "--set", "episode_steps=40", "--json", str(out),
                       "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        wait_for_line(proc.stderr, "episode 2/3 step  20", timeout_s=180)
        proc.send_signal(signal.SIGINT)
        rest = proc.stderr.read()
        assert proc.wait(timeout=60) == 130, rest
        pids = json.loads((run_dir / "pids.json").read_text())
    report = json.loads(out.read_text())
    assert report["status"] == "interrupted"
    assert [e["seed"] for e in report["episodes"]] == [6]  # the finished one, and only it
    assert report["episodes"][0]["steps"] == 40
    assert not any(pid_alive(pid) for pid in pids.values())


def test_a_killed_recorder_stops_the_run_but_keeps_the_finished_episodes(tmp_path: Path) -> None:
    out, run_dir = tmp_path / "out.json", tmp_path / "run"
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "3", "--seed", "9", "--policy", "keep",
                       "--record", str(tmp_path / "bag"),
                       "--json", str(out), "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=PIPE, text=True) as proc:
        wait_for_line(proc.stderr, "episode 2/3 step  20", timeout_s=180)
        pids = json.loads((run_dir / "pids.json").read_text())
        __import__("os").kill(pids["recorder"], signal.SIGKILL)
        rest = proc.stderr.read()
        assert proc.wait(timeout=60) not in (0, 130), rest
    assert "recorder exited with -9" in rest
    report = json.loads(out.read_text())
    assert report["status"] == "failed"
    assert [e["seed"] for e in report["episodes"]] == [9]
    assert not any(pid_alive(pid) for pid in pids.values())
