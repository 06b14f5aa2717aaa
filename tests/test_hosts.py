"""The stack across hosts and over an impaired link.

- pure: the fault injector's draws (seeded, in order, the loss share and mean delay asked for);
- ROS + network namespaces: a lockstep episode with the bridge on one host and the CAV nodes on
  another equals the episode of one host bit for bit, and the link between them carried it; an
  interrupted split run still removes its namespaces; the impaired real-time mode at 20 % loss
  has no collision and the fallback covers every command that did not arrive.

Every ROS process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (on the split hosts, with
the other host as its static peer) and a domain id of its own; every namespace a test's run
creates is removed at the end of the test, whatever happened.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cav_core.impairment import INBOUND, OUTBOUND, ImpairedLink, Impairment
from msgs_schema.observation import OBS_FIELDS
from tests.ros_helpers import (
    PATIENT,
    cav_namespaces,
    fresh_domain_id,
    launch_argv,
    needs_netns,
    process_group,
    replay_in_process,
    ros_env,
    wait_for_line,
)


# ---------------------------------------------------------------------------------- pure
def test_impairment_text_and_bounds() -> None:
    assert Impairment.parse("20:0.2", seed=4) == Impairment(20.0, 0.2, 4)
    assert not Impairment().active and Impairment(0.0, 0.05).active
    for bad in ("20", "x:0.1", "20:1.0", "-5:0.1", "nan:0.1", "20:-0.1"):
        with pytest.raises(ValueError):
            Impairment.parse(bad)


def test_a_link_loses_and_delays_as_asked_in_order_and_reproducibly() -> None:
    impairment = Impairment(delay_ms=20.0, loss=0.2, seed=9)
    link: ImpairedLink[int] = ImpairedLink(impairment, slot=3, direction=INBOUND)
    n = 20_000
    kept = [k for k in range(n) if link.offer(k, now_s=k * 0.001)]
    assert link.lost == n - len(kept)
    assert link.lost / n == pytest.approx(0.2, abs=0.01)
    times = [t for t, _ in link.queue]
    assert times == sorted(times)  # in order: never before a message offered ahead of it
    delays = [t - k * 0.001 for (t, _), k in zip(link.queue, kept, strict=True)]
    # FIFO only ever adds to an exponential delay; the raw draws' mean is the mean asked for.
    assert min(delays) >= 0.0 and np.mean(delays) >= 0.020
    raw = np.random.default_rng([9, 3, INBOUND])
    draws = [raw.exponential(20.0) for _ in range(n) if raw.random() >= 0.2]
    assert np.mean(draws) == pytest.approx(20.0, rel=0.05)
    now = kept[100] * 0.001
    assert link.due(now) == [k for k, t in zip(kept, times, strict=True) if t <= now]
    # The same seed, slot and direction lose the same messages; the other direction others.
    again: ImpairedLink[int] = ImpairedLink(impairment, slot=3, direction=INBOUND)
    assert [k for k in range(n) if again.offer(k, k * 0.001)] == kept
    other: ImpairedLink[int] = ImpairedLink(impairment, slot=3, direction=OUTBOUND)
    assert [k for k in range(n) if other.offer(k, k * 0.001)] != kept


def test_without_delay_a_message_is_due_at_once() -> None:
    link: ImpairedLink[str] = ImpairedLink(Impairment(0.0, 0.5, seed=1), slot=0,
                                           direction=OUTBOUND)
    offered = [m for m in "abcdefgh" if link.offer(m, 5.0)]
    assert link.due(5.0) == offered and link.next_due_s() is None


def _udp_frame(fragment_offset: int = 0, protocol: int = 17) -> bytes:
    """An Ethernet frame of an IPv4 datagram (UDP checksum 0xABCD) with ``fragment_offset``."""
    import struct

    payload = b"payload!"
    udp = struct.pack("!HHHH", 7400, 7411, 8 + len(payload), 0xABCD) + payload
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 1, fragment_offset, 64, protocol,
                     0, bytes([10, 0, 0, 1]), bytes([10, 0, 0, 2]))
    return bytes(6) + bytes([2, 0, 0, 0, 0, 1]) + b"\x08\x00" + ip + udp


def test_the_wire_clears_the_checksum_of_a_udp_datagram_first_fragment_only() -> None:
    from stack.wire import clear_udp_checksum, is_ipv4

    frame = _udp_frame()
    cleared = clear_udp_checksum(frame)
    assert is_ipv4(frame) and len(cleared) == len(frame)
    assert cleared[14 + 20 + 6:14 + 20 + 8] == b"\x00\x00"  # the UDP checksum: none
    assert cleared[:40] == frame[:40] and cleared[42:] == frame[42:]  # nothing else changed
    later_fragment = _udp_frame(fragment_offset=185)  # payload, not a UDP header, at that place
    assert clear_udp_checksum(later_fragment) == later_fragment
    tcp = _udp_frame(protocol=6)
    assert clear_udp_checksum(tcp) == tcp
    arp = bytes(12) + b"\x08\x06" + bytes(28)
    assert not is_ipv4(arp) and clear_udp_checksum(arp) == arp


# ---------------------------------------------------------------------------------- hosts


@needs_netns
@pytest.mark.ros
@pytest.mark.sumo
def test_split_hosts_give_the_episode_of_one_host_bit_for_bit(
    tmp_path: Path, clean_namespaces: None,
) -> None:
    from cav_nodes.policies import TeamPolicy
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv

    before = cav_namespaces()
    report_path, domain = tmp_path / "split.json", fresh_domain_id()
    argv = launch_argv(*PATIENT, "--episodes", "1", "--seed", "21", "--policy", "untrained",
                       "--set", "episode_steps=60", "--split-hosts", "--json", str(report_path),
                       "--run-dir", str(tmp_path / "run"), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    report = json.loads(report_path.read_text())
    hosts = report["hosts"]
    assert hosts["road_side"] != hosts["vehicles"]
    # Everything crossed the link: DDS saw no other way between the two hosts.
    assert min(hosts["link_bytes"].values()) > 100_000
    assert cav_namespaces() == before  # removed after the run
    assert report["episodes"][0]["fallback_steps"] == 0
    env = IntersectionEnv(EnvConfig.from_kwargs(episode_steps=60))
    try:  # the same seed and network in process: identical metrics and series
        replay_in_process(report, env, TeamPolicy.build("untrained"))
    finally:
        env.close()


@needs_netns
@pytest.mark.ros
@pytest.mark.sumo
def test_an_interrupted_split_run_still_removes_its_namespaces(
    tmp_path: Path, clean_namespaces: None,
) -> None:
    before = cav_namespaces()
    domain = fresh_domain_id()
    argv = launch_argv("--episodes", "50", "--seed", "2", "--policy", "accelerate",
                       "--split-hosts", "--run-dir", str(tmp_path / "run"),
                       "--domain-id", str(domain))
    with process_group(argv, ros_env(domain), stderr=subprocess.PIPE, text=True) as proc:
        assert proc.stderr is not None
        lines = wait_for_line(proc.stderr, "stepping", timeout_s=180)
        assert any("hosts: road side cav-" in line for line in lines)
        assert len(cav_namespaces() - before) == 2
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
    assert cav_namespaces() == before


@pytest.mark.ros
@pytest.mark.sumo
def test_impaired_real_time_at_20_percent_loss_has_no_collision_and_the_fallback_covers(
    tmp_path: Path,
) -> None:
    from bags.decode import read_bag_episodes

    report_path, bag, domain = tmp_path / "impaired.json", tmp_path / "bag", fresh_domain_id()
    argv = launch_argv("--episodes", "1", "--seed", "40", "--policy", "default",
                       "--set", "warmup_steps=300", "--set", "episode_steps=120",
                       "--mode", "realtime", "--impair", "20:0.2", "--record", str(bag),
                       "--no-markers", "--json", str(report_path),
                       "--run-dir", str(tmp_path / "run"), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    report = json.loads(report_path.read_text())
    (episode,) = report["episodes"]
    assert episode["collisions"] == 0
    assert episode["fallback_steps"] > 0
    impairment = report["impairment"]
    assert (impairment["delay_ms"], impairment["loss"], impairment["seed"]) == (20.0, 0.2, 40)
    lost = sum(n["inbound"]["lost"] + n["outbound"]["lost"] for n in impairment["nodes"].values())
    offered = sum(n["inbound"]["offered"] + n["outbound"]["offered"]
                  for n in impairment["nodes"].values())
    assert len(impairment["nodes"]) == 8 and 0.1 < lost / offered < 0.3
    # Every occupied slot-step got either the agent's valid command or the fallback: none was
    # left without a driver (the bag's step status says which, per slot and step).
    (decoded,) = read_bag_episodes(bag)
    occupied = decoded.obs[:-1, :, OBS_FIELDS.index("occupied")] > 0.5
    covered = (decoded.actions >= 0) | decoded.fallback
    assert np.array_equal(covered, occupied)
    assert int(decoded.fallback.sum()) == episode["fallback_steps"]
    assert math.isfinite(episode["avg_speed_mps"])


_RECEIVE = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], 7400))
s.settimeout(3.0)
print("bound", flush=True)
got = []
try:
    while True:
        got.append(int(s.recv(2048)[:6]))
except TimeoutError:
    pass
print(" ".join(map(str, got)), flush=True)
"""
_SEND = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for k in range(int(sys.argv[2]), int(sys.argv[3])):
    s.sendto(b"%06d" % k + bytes(200), (sys.argv[1], 7400))
    time.sleep(0.0005)
"""


@needs_netns
@pytest.mark.parametrize("wire", [False, True])
def test_hosts_are_created_with_their_veths_running_for_a_participant_made_at_once(
    wire: bool, clean_namespaces: None,
) -> None:
    """Fast DDS leaves out an interface that is not yet running when a participant is created;
    the kernel marks a veth running up to a second after it is set up. ``create`` returns only
    once both hosts' veths are running, so the launcher's participant, made right after, sees
    its host's address (before, it announced 127.0.0.1 only about half the time)."""
    import threading
    import uuid

    from stack.netns import HostPair, _is_running, enter

    hosts = HostPair(uuid.uuid4().hex[:12], wire=wire).create()
    seen: dict[str, bool] = {}

    def look(ns: str, iface: str) -> None:
        enter(ns)
        seen[ns] = _is_running(iface)

    try:
        for ns, iface in ((hosts.road_side, hosts.road_if), (hosts.vehicles, hosts.vehicles_if)):
            thread = threading.Thread(target=look, args=(ns, iface))
            thread.start()
            thread.join(timeout=10)
        assert seen == {hosts.road_side: True, hosts.vehicles: True}
    finally:
        hosts.remove()


@needs_netns
def test_the_wire_is_clean_until_started_then_loses_the_share_asked_and_counts_every_frame(
    tmp_path: Path, clean_namespaces: None,
) -> None:
    """Real frames through :mod:`stack.wire` between two hosts of a :class:`HostPair`: before
    ``SIGUSR1`` every datagram arrives; after it a share near the loss asked is lost, and what
    the relay says it forwarded is exactly what arrived, in order."""
    import uuid

    from stack.netns import HostPair

    hosts = HostPair(uuid.uuid4().hex[:12], wire=True).create()
    relay = receiver = None
    try:
        assert set(cav_namespaces()) >= {hosts.road_side, hosts.vehicles, hosts.wire_ns}
        out = tmp_path / "wire.json"
        relay = subprocess.Popen(
            ["ip", "netns", "exec", hosts.wire_ns, sys.executable, "-m", "stack.wire",
             "--road", hosts.wire_road_if, "--vehicles", hosts.wire_vehicles_if,
             "--loss", "0.3", "--seed", "5", "--out", str(out)],
            stdout=subprocess.PIPE, text=True)
        assert relay.stdout is not None and "forwarding" in relay.stdout.readline()
        receiver = subprocess.Popen(
            ["ip", "netns", "exec", hosts.vehicles, sys.executable, "-c", _RECEIVE,
             hosts.vehicles_ip], stdout=subprocess.PIPE, text=True)
        assert receiver.stdout is not None and "bound" in receiver.stdout.readline()

        def send(first: int, last: int) -> None:
            subprocess.run(["ip", "netns", "exec", hosts.road_side, sys.executable, "-c", _SEND,
                            hosts.vehicles_ip, str(first), str(last)], check=True)

        send(0, 500)  # clean: the link is not impaired yet
        time.sleep(0.3)  # the relay has forwarded all of them
        relay.send_signal(signal.SIGUSR1)
        time.sleep(0.3)
        send(500, 2500)
        received = [int(k) for k in receiver.communicate(timeout=30)[0].split()]
        relay.send_signal(signal.SIGTERM)
        assert relay.wait(timeout=10) == 0
    finally:
        for proc in (relay, receiver):
            if proc is not None and proc.poll() is None:
                proc.kill()
        hosts.remove()
    counts = json.loads(out.read_text())["road_side_to_vehicles"]
    assert received[:500] == list(range(500))  # every datagram before the start, in order
    impaired = received[500:]
    assert impaired == sorted(impaired) and set(impaired) <= set(range(500, 2500))
    assert counts["offered"] == 2000 and counts["forwarded"] == len(impaired)
    assert counts["lost"] == 2000 - len(impaired)
    assert 0.25 < counts["lost"] / 2000 < 0.35
    assert counts["clean_before_start"] >= 500 and counts["ip_fragments"] == 0
    assert not {hosts.road_side, hosts.vehicles, hosts.wire_ns} & cav_namespaces()


def _wire_run(tmp_path: Path, qos: str) -> tuple[dict, Path]:
    """A real-time episode across two hosts whose link loses 20 % of the frames (``--wire``),
    under ``qos``; the run's JSON and its lean bag."""
    report_path, bag, domain = tmp_path / f"{qos}.json", tmp_path / f"{qos}-bag", fresh_domain_id()
    argv = launch_argv("--episodes", "1", "--seed", "42", "--policy", "default",
                       "--set", "warmup_steps=300", "--set", "episode_steps=100",
                       "--mode", "realtime", "--split-hosts", "--wire", "0:0.2", "--qos", qos,
                       "--record", str(bag), "--no-markers", "--json", str(report_path),
                       "--run-dir", str(tmp_path / f"run-{qos}"), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    return json.loads(report_path.read_text()), bag


@needs_netns
@pytest.mark.ros
@pytest.mark.sumo
def test_frames_lost_on_the_wire_hold_up_reliable_topics_and_skip_best_effort_ones(
    tmp_path: Path, clean_namespaces: None,
) -> None:
    """Below DDS the QoS choice matters: at 20 % frame loss a reliable topic delivers in order,
    so one lost frame holds every later state of that topic until the writer's repair (seconds,
    at Fast DDS's default heartbeat), while best effort drops it and delivers the next. Both runs
    stay safe (no collision, the fallback drives every slot-step without a valid command); the
    fallback share is higher under reliable."""
    from experiments.impairment import coverage

    before = cav_namespaces()
    shares = {}
    for qos in ("best-effort", "reliable"):
        report, bag = _wire_run(tmp_path, qos)
        assert report["qos"] == qos and report["status"] == "complete"
        (episode,) = report["episodes"]
        assert episode["collisions"] == 0 and episode["fallback_steps"] > 0
        frames = report["hosts"]["wire_frames"]
        assert (frames["loss"], frames["seed"], frames["unit"]) == (0.2, 42, "ethernet frame")
        for way in ("road_side_to_vehicles", "vehicles_to_road_side"):
            counts = frames[way]
            assert counts["offered"] > 1000 and 0.15 < counts["lost"] / counts["offered"] < 0.25
            assert counts["forwarded"] == counts["offered"] - counts["lost"]  # nothing queued
        occupied, fallback, uncovered = coverage(bag)
        assert uncovered == 0 and fallback == episode["fallback_steps"]
        shares[qos] = fallback / occupied
    assert shares["reliable"] > shares["best-effort"]
    assert cav_namespaces() == before  # the wire's namespace went with the hosts'


def test_the_impairment_table_needs_its_unimpaired_cell(tmp_path: Path, capsys) -> None:
    from experiments.methods import main

    assert main(["impairment", "--out", str(tmp_path), "--delays", "20,50"]) == 2
    assert "must include 0 (the unimpaired cell)" in capsys.readouterr().err
    assert main(["impairment", "--out", str(tmp_path), "--episodes", "0"]) == 2
    assert main(["impairment", "--out", str(tmp_path), "--qos", "reliable,fast"]) == 2
    assert "--qos 'reliable,fast'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written


def test_launch_refuses_a_malformed_impairment(capsys) -> None:
    from stack.launch import main

    assert main(["--impair", "20"]) == 2
    assert "--impair: impairment '20' must be DELAY_MS:LOSS" in capsys.readouterr().err
    assert main(["--impair", "20:1.5"]) == 2
    assert "must be a share in [0, 1)" in capsys.readouterr().err
    assert main(["--wire", "20:0.1"]) == 2
    assert "--wire impairs the link between the hosts: give --split-hosts too" in (
        capsys.readouterr().err)
    with pytest.raises(SystemExit):
        main(["--qos", "sometimes"])
    assert "invalid choice: 'sometimes'" in capsys.readouterr().err


class _Answer:
    """A finished service call (what ``call_async`` returns, once answered)."""

    def __init__(self, result: object) -> None:
        self._result = result

    def done(self) -> bool:
        return True

    def result(self) -> object:
        return self._result


def test_a_refused_configure_fails_a_node_only_if_it_is_still_unconfigured() -> None:
    """A late duplicate ``configure`` (a request repaired after its retry, over a lossy link) is
    refused by a node that is already inactive: no failure. A node still unconfigured after a
    refused ``configure`` has failed."""
    from lifecycle_msgs.srv import ChangeState, GetState

    from stack.lifecycle import LifecycleManager, ManagedNode

    def state(label: str) -> _Answer:
        response = GetState.Response()
        response.current_state.label = label
        return _Answer(response)

    for label_after, failed in (("inactive", None), ("unconfigured", "configure failed")):
        node = ManagedNode("cav_0", get_state=None, change_state=None)
        node.pending, node.pending_kind = _Answer(ChangeState.Response(success=False)), "configure"
        LifecycleManager._answered(node)
        assert node.label == "unknown" and node.failed is None  # asked again before judging
        node.pending, node.pending_kind = state(label_after), "get_state"
        LifecycleManager._answered(node)
        assert (node.label, node.failed) == (label_after, failed)
