"""rosbag2 bags of the contract topics: writing (for the recorder node) and crash recovery.

Bags are real rosbag2 bags written with the pure-Python ``rosbags`` library: MCAP storage with
zstd-compressed chunks and a ``metadata.yaml``. To survive a ``SIGKILL``, the writer closes the
pending chunk and flushes it to disk every ``flush_interval_s`` (0.25 s); a killed recorder
therefore leaves an MCAP file without its summary and no ``metadata.yaml``, whose complete
chunks hold all but the last moments. :func:`recover_bag` reads those chunks back (with the
independent ``mcap`` reader, which tolerates the missing tail) and writes them into a new,
complete bag.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

from msgs_schema.topics import TopicSpec

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagWriter:
    """Write serialized (CDR) messages of known topics into a new bag folder."""

    def __init__(
        self, path: Path, topics: tuple[TopicSpec, ...], flush_interval_s: float = 0.25
    ) -> None:
        self.path = Path(path)
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self.connections = {
            spec.name: self.writer.add_connection(spec.name, spec.msgtype, typestore=TYPESTORE)
            for spec in topics
        }
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.count = 0

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        self.writer.write(self.connections[topic], timestamp_ns, data)
        self.count += 1
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Close the pending chunk and push it to disk (crash safety; see the module doc)."""
        storage = self.writer.storage
        if storage is not None and storage.chunk.bio.tell():
            storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Finish the MCAP summary and write ``metadata.yaml``."""
        self.writer.close()


@dataclass(frozen=True)
class RecoveryReport:
    source: Path
    recovered: Path
    messages: int


def mcap_file(bag: Path) -> Path:
    files = sorted(Path(bag).glob("*.mcap"))
    if len(files) != 1:
        raise FileNotFoundError(f"{bag}: expected one .mcap file, found {len(files)}")
    return files[0]


def recover_bag(bag: Path, out: Path | None = None) -> RecoveryReport:
    """Rebuild a complete bag from the readable part of a bag whose writer died.

    Reads the MCAP stream record by record and stops quietly at the first truncated record.
    The new bag goes to ``out`` (default: ``<bag>-recovered``).
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    source = mcap_file(bag)
    out = Path(out) if out is not None else Path(f"{bag}-recovered")
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    messages: list[tuple[str, str, int, bytes]] = []
    with source.open("rb") as stream:
        reader = StreamReader(stream, skip_magic=False, emit_chunks=False)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, schemas[record.schema_id])
                elif isinstance(record, Message):
                    topic, msgtype = channels[record.channel_id]
                    messages.append((topic, msgtype, record.log_time, bytes(record.data)))
        except (McapError, EOFError, ValueError, KeyError):
            pass  # the truncated tail: everything before it is kept
    topics = tuple(
        TopicSpec(name, msgtype) for name, msgtype in sorted({(t, m) for t, m, _, _ in messages})
    )
    writer = BagWriter(out, topics)
    for topic, _, stamp, data in sorted(messages, key=lambda m: m[2]):
        writer.write(topic, stamp, data)
    writer.close()
    return RecoveryReport(bag, out, len(messages))
