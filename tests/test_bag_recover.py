"""Crash recovery of bags (:func:`sim_bridge.bags.recover_bag`) on real, damaged bags.

The bags are written by :class:`sim_bridge.bags.BagWriter` with real CDR messages and several
chunks on disk; a killed recorder is simulated by copying the ``.mcap`` of a writer that was never
closed, or by truncating a closed bag's ``.mcap`` at many offsets and dropping ``metadata.yaml``.
Whatever the damage, recovery either raises :class:`RecoveryError` or writes a complete bag whose
messages are a prefix of the original ones.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from msgs_schema.topics import TopicSpec
from sim_bridge.bags import TYPESTORE, BagWriter, RecoveryError, RecoveryReport, recover_bag

Clock = TYPESTORE.types["rosgraph_msgs/msg/Clock"]
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]
TOPICS = (
    TopicSpec("/clock", "rosgraph_msgs/msg/Clock"),
    TopicSpec("/stamp", "builtin_interfaces/msg/Time"),
)
N_MESSAGES = 240
PER_CHUNK = 20  # an explicit flush every 20 messages: 12 chunks
STEP_NS = 100_000_000  # 0.1 s, as the bridge's clock

Message = tuple[str, int, bytes]


def write_messages(writer: BagWriter, count: int = N_MESSAGES) -> list[Message]:
    """Write ``count`` messages (alternating topics, increasing stamps), a chunk every 20."""
    written = []
    for k in range(count):
        stamp = 1_000 * 10**9 + k * STEP_NS
        time_msg = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
        if k % 2 == 0:
            topic, msg = "/clock", Clock(clock=time_msg)
        else:
            topic, msg = "/stamp", time_msg
        data = TYPESTORE.serialize_cdr(msg, msg.__msgtype__)
        writer.write(topic, stamp, bytes(data))
        written.append((topic, stamp, bytes(data)))
        if (k + 1) % PER_CHUNK == 0:
            writer.flush()
    return written


def read_messages(bag: Path) -> list[Message]:
    """Every message of a complete bag, through the ``rosbags`` reader (which must open it)."""
    with Reader(bag) as reader:
        return [(conn.topic, stamp, bytes(raw)) for conn, stamp, raw in reader.messages()]


def snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    """Name -> (mtime, content) of every file in a folder, to tell it was left untouched."""
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def complete_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Message]]:
    """A closed, complete bag of 240 messages in 12 chunks, and its messages."""
    bag = tmp_path_factory.mktemp("complete") / "bag-complete"
    writer = BagWriter(bag, TOPICS, flush_interval_s=1e9)
    messages = write_messages(writer)
    writer.close()
    assert read_messages(bag) == messages
    return bag, messages


def killed_copy(bag: Path, folder: Path, size: int | None = None) -> Path:
    """A bag folder holding the first ``size`` bytes (all by default) of ``bag``'s .mcap only."""
    folder.mkdir()
    source = next(bag.glob("*.mcap"))
    (folder / source.name).write_bytes(source.read_bytes()[:size])
    return folder


def assert_recovered_prefix(report: RecoveryReport, original: list[Message]) -> list[Message]:
    """The recovered bag opens, and its messages are the first ``report.messages`` originals."""
    assert (report.recovered / "metadata.yaml").exists()
    recovered = read_messages(report.recovered)
    assert len(recovered) == report.messages > 0
    assert recovered == original[: len(recovered)]
    return recovered


def test_killed_writer_recovers_every_flushed_chunk(tmp_path: Path) -> None:
    bag = tmp_path / "bag-live"
    writer = BagWriter(bag, TOPICS, flush_interval_s=1e9)
    try:
        messages = write_messages(writer, count=5 * PER_CHUNK + 7)  # 7 still in the open chunk
        killed = killed_copy(bag, tmp_path / "bag-killed")
    finally:
        writer.close()
    assert not (killed / "metadata.yaml").exists()

    report = recover_bag(killed)

    assert report == RecoveryReport(killed, tmp_path / "bag-killed-recovered", 5 * PER_CHUNK)
    assert assert_recovered_prefix(report, messages) == messages[: 5 * PER_CHUNK]
    with Reader(report.recovered) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            spec.name: spec.msgtype for spec in TOPICS
        }
    # Written into a temporary sibling and renamed: nothing else is left beside the output.
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "bag-killed", "bag-killed-recovered", "bag-live"
    ]


def test_truncation_at_any_offset_recovers_a_prefix_or_raises_recovery_error(
    tmp_path: Path, complete_bag: tuple[Path, list[Message]]
) -> None:
    bag, messages = complete_bag
    size = next(bag.glob("*.mcap")).stat().st_size
    step = max(1, size * 7 // 100)
    offsets = sorted(
        {o for base in range(0, size, step) for o in (base, base + 9)}
        | {size - d for d in (1, 2, 4, 7, 8, 9, 17, 33, 64, 100, 200, 400, 800)}
        | {1, 4, 8, 9, 12, 17, 30, 60, size}
    )
    counts = []
    for offset in offsets:
        damaged = killed_copy(bag, tmp_path / f"cut-{offset}", size=offset)
        try:
            report = recover_bag(damaged)
        except RecoveryError as exc:
            assert str(damaged) in str(exc)
            assert not (tmp_path / f"cut-{offset}-recovered").exists()
            counts.append(0)
            continue
        assert_recovered_prefix(report, messages)
        counts.append(report.messages)
    assert counts == sorted(counts)  # more bytes never recover fewer messages
    assert counts[-1] == N_MESSAGES  # the whole file (as if only metadata.yaml were lost)
    assert sum(c > 0 for c in counts) > len(counts) // 2
    assert 0 < min(c for c in counts if c) < N_MESSAGES
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


def test_complete_bag_is_copied(
    tmp_path: Path, complete_bag: tuple[Path, list[Message]]
) -> None:
    bag, messages = complete_bag
    report = recover_bag(bag, tmp_path / "copy")
    assert report.messages == N_MESSAGES and not report.already
    assert read_messages(report.recovered) == messages


def test_second_run_leaves_the_recovered_bag_alone(
    tmp_path: Path, complete_bag: tuple[Path, list[Message]]
) -> None:
    bag, messages = complete_bag
    damaged = killed_copy(bag, tmp_path / "bag", size=next(bag.glob("*.mcap")).stat().st_size // 2)
    first = recover_bag(damaged)
    assert not first.already
    before = snapshot(first.recovered)

    second = recover_bag(damaged)

    assert second.already
    assert (second.source, second.recovered, second.messages) == (
        first.source, first.recovered, first.messages
    )
    assert snapshot(second.recovered) == before
    assert_recovered_prefix(second, messages)


def test_a_staging_folder_left_by_a_killed_recovery_is_no_obstacle(
    tmp_path: Path, complete_bag: tuple[Path, list[Message]]
) -> None:
    bag, messages = complete_bag
    damaged = killed_copy(bag, tmp_path / "bag")
    stale = tmp_path / ".bag-recovered.killed.partial" / "bag-recovered"
    stale.mkdir(parents=True)
    (stale / "bag-recovered.mcap").write_bytes(b"\x89MCAP0\r\n")
    report = recover_bag(damaged)
    assert report.messages == N_MESSAGES and read_messages(report.recovered) == messages
    assert sorted(p.name for p in report.recovered.iterdir()) == [
        "bag-recovered.mcap", "metadata.yaml"
    ]
    assert stale.exists()  # not this recovery's to delete: another one may still be running


def test_existing_output_that_is_no_finished_recovery_is_refused(
    tmp_path: Path, complete_bag: tuple[Path, list[Message]]
) -> None:
    bag, _ = complete_bag
    damaged = killed_copy(bag, tmp_path / "bag")
    out = tmp_path / "bag-recovered"

    out.mkdir()  # e.g. left by hand, or half a bag
    (out / "bag-recovered.mcap").write_bytes(b"\x89MCAP0\r\n")
    before = snapshot(out)
    with pytest.raises(RecoveryError, match=r"not a complete bag.*remove it"):
        recover_bag(damaged)
    assert snapshot(out) == before

    other = tmp_path / "other"
    shutil.copytree(bag, other)  # a complete bag, but not a recovery of this one
    with pytest.raises(RecoveryError, match=r"not a recovery of this bag.*remove it"):
        recover_bag(damaged, other)

    (tmp_path / "file").write_text("x")
    with pytest.raises(RecoveryError, match="not a bag folder"):
        recover_bag(damaged, tmp_path / "file")
    with pytest.raises(RecoveryError, match="another folder than the bag"):
        recover_bag(damaged, damaged)


def test_missing_bag_and_wrong_mcap_files_raise_recovery_error(
    tmp_path: Path, complete_bag: tuple[Path, list[Message]]
) -> None:
    with pytest.raises(RecoveryError, match="does not exist"):
        recover_bag(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RecoveryError, match=r"expected one \.mcap file, found 0"):
        recover_bag(empty)
    two = killed_copy(complete_bag[0], tmp_path / "two")
    shutil.copy(next(two.glob("*.mcap")), two / "second.mcap")
    with pytest.raises(RecoveryError, match="found 2"):
        recover_bag(two)
    (tmp_path / "plain-file").write_text("x")
    with pytest.raises(RecoveryError, match="not a bag folder"):
        recover_bag(tmp_path / "plain-file")


@pytest.mark.parametrize("content", [b"\x89MC", os.urandom(4096)], ids=["short", "random"])
def test_a_file_that_is_not_mcap_raises_recovery_error(tmp_path: Path, content: bytes) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag.mcap").write_bytes(content)
    with pytest.raises(RecoveryError, match=re.escape(f"{bag}: bag.mcap is not an MCAP file")):
        recover_bag(bag)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]


def test_nothing_recoverable_raises_recovery_error(
    tmp_path: Path, complete_bag: tuple[Path, list[Message]]
) -> None:
    # A recorder killed before its first chunk reached the disk: the file is still empty.
    live = tmp_path / "live"
    writer = BagWriter(live, TOPICS, flush_interval_s=1e9)
    try:
        write_messages(writer, count=PER_CHUNK - 1)
        never_flushed = killed_copy(live, tmp_path / "never-flushed")
    finally:
        writer.close()
    assert next(never_flushed.glob("*.mcap")).stat().st_size == 0
    with pytest.raises(RecoveryError, match=r"nothing to recover.*is empty"):
        recover_bag(never_flushed)

    # Cut after the header record, or inside the first chunk.
    bag, _ = complete_bag
    head = next(bag.glob("*.mcap")).read_bytes()[:17]
    first_chunk = 8 + 9 + int.from_bytes(head[9:17], "little")
    for offset in (first_chunk, first_chunk + 9, first_chunk + 100):
        cut = killed_copy(bag, tmp_path / f"cut-{offset}", size=offset)
        with pytest.raises(RecoveryError, match=r"nothing to recover.*reading stopped at byte"):
            recover_bag(cut)

    # The MCAP magic followed by garbage.
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "garbage.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(4096))
    with pytest.raises(RecoveryError, match="nothing to recover"):
        recover_bag(garbage)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith("recovered") or
                p.name.startswith(".")]
