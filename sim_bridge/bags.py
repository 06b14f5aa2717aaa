"""rosbag2 bags of the contract topics: writing (for the recorder node) and crash recovery.

Bags are real rosbag2 bags written with the pure-Python ``rosbags`` library: MCAP storage with
zstd-compressed chunks and a ``metadata.yaml``. To survive a ``SIGKILL``, the writer closes the
pending chunk and flushes it to disk every ``flush_interval_s`` (0.25 s); a killed recorder
therefore leaves an MCAP file without its summary and no ``metadata.yaml``, whose complete
chunks hold all but the last moments. :func:`recover_bag` reads those chunks back (with the
independent ``mcap`` stream reader, stopping at the first damaged or missing record) and writes
them into a new, complete bag, atomically; every way it can fail raises :class:`RecoveryError`.

A recovery records which state of its source it was taken from (the ``.mcap``'s size and
modification time): running it again leaves a recovery of the same source as it is, and redoes
one taken from an earlier state (say, while the recorder was still writing), replacing it only
once the new one is complete and holds no fewer messages. A recovery of another run (the run id
of the bag's spec message differs: a second recording at the same path, not a later state of the
first) is refused with :class:`RecoveryRefusedError` unless ``overwrite`` says to replace it. A
bag written with ``lock=True`` (the recorder's) holds :data:`LOCK_NAME` (the writer's process id
and host) until it is closed; recovery warns (:attr:`RecoveryReport.warnings`) when the source
looks still being written: its writer's lock held by a live process, the file growing while it
was read, or, without a lock, no ``metadata.yaml`` and a modification moments ago.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, cast

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

from msgs_schema.topics import SPEC_TOPIC, TopicSpec

if TYPE_CHECKING:
    from mcap.data_stream import ReadDataStream
    from rosbags.rosbag2.storage_mcap import McapWriter

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def read_messages(bag: Path, wanted: Collection[str] | None = None) -> Iterator[tuple[str, Any]]:
    """``(topic, message)`` of every message of a complete bag, in order, or of the topics in
    ``wanted`` only (the others are not even decoded)."""
    with Reader(bag) as reader:
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        for connection, _, raw in reader.messages(connections=connections):
            yield connection.topic, TYPESTORE.deserialize_cdr(raw, connection.msgtype)


def bag_topics(bag: Path) -> set[str]:
    """The topics a complete bag holds (from its index: nothing is decoded)."""
    with Reader(bag) as reader:
        return {c.topic for c in reader.connections}


def bag_message_counts(bag: Path) -> dict[str, int]:
    """Topic -> number of messages of a complete bag (from its metadata: nothing is read); a
    topic the bag has a connection for but no message of counts 0."""
    counts: dict[str, int] = {}
    with Reader(bag) as reader:
        for connection in reader.connections:
            counts[connection.topic] = counts.get(connection.topic, 0) + connection.msgcount
    return counts


SPEC_MSGTYPE = "std_msgs/msg/String"
"""The message type of :data:`msgs_schema.topics.SPEC_TOPIC` (a run description as JSON)."""


def spec_run_id(data: bytes) -> str | None:
    """The run id of a spec message (the CDR of a ``std_msgs/String`` holding a run description,
    :class:`cav_core.spec.RunDescription`), or ``None`` where it holds none."""
    try:
        message: Any = TYPESTORE.deserialize_cdr(data, SPEC_MSGTYPE)
        value = json.loads(message.data)
    except Exception:  # not a String, not JSON: no run id to tell
        return None
    run_id = value.get("run_id") if isinstance(value, dict) else None
    return run_id if isinstance(run_id, str) else None


class BagWriter:
    """Write serialized (CDR) messages of known topics into a new bag folder."""

    def __init__(
        self, path: Path, topics: tuple[TopicSpec, ...], flush_interval_s: float = 0.25,
        lock: bool = False,
    ) -> None:
        self.path = Path(path)
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self.lock: Path | None = None
        """:data:`LOCK_NAME` in the bag while it is written (``lock=True``), removed by close."""
        if lock:
            self.lock = self.path / LOCK_NAME
            self.lock.write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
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
        self.flush_if_due()

    def flush_if_due(self) -> None:
        """Flush if ``flush_interval_s`` has passed since the last flush. Called on every write
        and, by the recorder, between messages too, so the last messages before a quiet spell
        reach the disk without waiting for the next one."""
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Close the pending chunk and push it to disk (crash safety; see the module doc)."""
        # The MCAP storage plugin (opened in __init__); chunk and bio are its own.
        storage = cast("McapWriter | None", self.writer.storage)
        if storage is not None and storage.chunk.bio.tell():
            storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Finish the MCAP summary and write ``metadata.yaml`` (then drop the lock, if any)."""
        self.writer.close()
        if self.lock is not None:
            self.lock.unlink(missing_ok=True)
            self.lock = None


LOCK_NAME = ".recording.lock"
"""File in a bag folder while its writer (with ``lock=True``) has not closed it: JSON with the
writer's ``pid`` and ``host``. A killed writer leaves it behind, with a dead process id."""
RECENT_S = 5.0
"""A bag without ``metadata.yaml`` (and no lock) modified less than this long ago may still be
being written."""


def truncated_mcap(bag: Path) -> Path | None:
    """The ``.mcap`` of a bag with a ``metadata.yaml`` whose file does not end with the MCAP
    magic (cut short: copied while written, a full disk...), or ``None`` (not such a bag)."""
    bag = Path(bag)
    if not (bag / "metadata.yaml").exists():
        return None
    try:
        source = mcap_file(bag)
        size = source.stat().st_size
        with source.open("rb") as stream:
            if size < 2 * len(_MCAP_MAGIC):
                return source
            stream.seek(size - len(_MCAP_MAGIC))
            return None if stream.read() == _MCAP_MAGIC else source
    except OSError:
        return None


def truncation_hint(bag: Path) -> str | None:
    """A message for a truncated bag (see :func:`truncated_mcap`) naming the repair, or ``None``."""
    source = truncated_mcap(bag)
    if source is None:
        return None
    return (f"bag {bag} looks truncated: {source.name} does not end with the MCAP end magic "
            f"(the file was cut short); run `cav-bag recover {bag}` to rebuild a complete bag "
            "from what it holds")


def writer_alive(bag: Path) -> str | None:
    """Why ``bag`` is still being written by a live writer of this host (its lock names a live
    process), ``"unknown"`` for a lock of another host or an unreadable one, ``None`` for no
    lock or a dead writer's."""
    lock = Path(bag) / LOCK_NAME
    try:
        held = json.loads(lock.read_text())
        pid, host = int(held["pid"]), str(held["host"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        return "unknown"
    if host != socket.gethostname():
        return "unknown"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    try:  # a zombie is no writer
        with open(f"/proc/{pid}/stat") as f:
            if f.read().rsplit(")", 1)[-1].split()[0] == "Z":
                return None
    except (OSError, IndexError):
        pass
    return f"its writer (process {pid}) still holds {LOCK_NAME}"


#: Key in a recovered bag's ``metadata.yaml`` ``custom_data``: the absolute path of the bag it was
#: recovered from. A second recovery finds it and leaves the earlier output alone.
RECOVERED_FROM_KEY = "cav.recovered_from"
#: Key beside :data:`RECOVERED_FROM_KEY`: ``"<size>:<mtime_ns>"`` of the source ``.mcap`` when the
#: recovery read it. A recovery whose source has changed since is stale and redone.
RECOVERED_STATE_KEY = "cav.recovered_from_state"

_MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecoveryError(RuntimeError):
    """A bag could not be recovered; the message names the bag and says why."""


class RecoveryRefusedError(RecoveryError):
    """The output holds the recovery of another run than the bag's: nothing was done (recover
    with ``overwrite=True`` to replace it)."""


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_bag` did.

    ``messages`` is the number of messages in ``recovered``; ``already`` is true when
    ``recovered`` was left as an earlier recovery of the same bag, of the same state of its
    ``.mcap``, had written it (and ``messages`` was read from it) instead of being written now;
    ``replaced`` is the message count of a stale earlier recovery this one replaced, and
    ``replaced_run`` its run id where it was another run's (replaced with ``overwrite``);
    ``run_id`` is the run id of the recovered bag's spec message (``None``: it holds none).
    ``warnings`` say why the source may still be being written (the recovery is then a
    snapshot: recover again once its recorder has stopped); a heuristic, so they take no part
    in comparing reports.
    """

    source: Path
    recovered: Path
    messages: int
    already: bool = False
    warnings: tuple[str, ...] = field(default=(), compare=False)
    replaced: int | None = None
    run_id: str | None = None
    replaced_run: str | None = None


def mcap_file(bag: Path) -> Path:
    """The one ``.mcap`` file of a bag folder (raises ``FileNotFoundError`` for none or several)."""
    files = sorted(Path(bag).glob("*.mcap"))
    if len(files) != 1:
        raise FileNotFoundError(f"{bag}: expected one .mcap file, found {len(files)}")
    return files[0]


class _ExactReader:
    """Binary stream that returns exactly the bytes asked for or raises ``EOFError``.

    The ``mcap`` reader accepts short reads silently (a record cut by the truncation would come
    back with part of its bytes) and allocates whatever length a damaged record declares; this
    view turns both into an error at the damaged record, before anything is allocated.
    """

    def __init__(self, raw: IO[bytes], size: int) -> None:
        self.raw = raw
        self.left = size

    def read(self, n: int = -1) -> bytes:
        if n < 0 or n > self.left:
            raise EOFError(f"record runs past the end of the data ({n} bytes wanted, "
                           f"{self.left} left)")
        data = self.raw.read(n)
        if len(data) != n:
            raise EOFError(f"short read ({len(data)} of {n} bytes)")
        self.left -= n
        return data


def _chunk_records(chunk: Any) -> list[Any]:
    """Decompress a chunk and parse all its records, or raise if any part of it is damaged.

    All or nothing, so that a damaged chunk adds none of its messages.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import get_chunk_data_stream

    decompressed, size = get_chunk_data_stream(chunk)
    if size != chunk.uncompressed_size:
        raise ValueError(f"chunk decompresses to {size} bytes, not {chunk.uncompressed_size}")
    # mcap declares IO[bytes] but only ever calls read(n), which _ExactReader has.
    stream = ReadDataStream(_ExactReader(io.BytesIO(decompressed.read(size)), size))  # type: ignore[arg-type]
    readers: dict[int, Callable[[ReadDataStream], Any]] = {
        Opcode.CHANNEL: Channel.read,
        Opcode.SCHEMA: Schema.read,
    }
    records: list[Any] = []
    while stream.count < size:
        opcode = stream.read1()
        length = stream.read8()
        start = stream.count
        if opcode == Opcode.MESSAGE:
            records.append(Message.read(stream, length))
        elif opcode in readers:
            records.append(readers[opcode](stream))
        else:
            stream.read(length)
        if stream.count - start != length:
            raise ValueError(f"record of opcode {opcode:#x} does not fill its declared length")
    return records


def _read_mcap(
    bag: Path, source: Path
) -> tuple[dict[str, str], list[tuple[str, int, bytes]], str]:
    """Topics (name -> message type, in file order), messages (topic, log time, CDR bytes), and
    where and why reading stopped.

    Reads up to the first damaged or missing record and keeps everything before it, at chunk
    granularity: a chunk counts only if all of it reads back. Raises :class:`RecoveryError` if
    the file cannot be opened, is empty, does not start with the MCAP magic, or uses a
    compression whose decompressor is not installed (which is no damage: nothing would be read).
    """
    from mcap.exceptions import UnsupportedCompressionError
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    topics: dict[str, str] = {}
    messages: list[tuple[str, int, bytes]] = []

    def take(record: Any) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = (record.topic, schemas[record.schema_id])
            topics.setdefault(record.topic, schemas[record.schema_id])
        elif isinstance(record, Message):
            topic, _ = channels[record.channel_id]
            messages.append((topic, record.log_time, bytes(record.data)))

    try:
        size = source.stat().st_size
        stream = source.open("rb")
    except OSError as exc:
        raise RecoveryError(f"{bag}: cannot read {source.name}: {exc}") from exc
    with stream:
        if size == 0:
            raise RecoveryError(f"{bag}: nothing to recover: {source.name} is empty (its writer "
                                "died before anything reached the disk)")
        if stream.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise RecoveryError(f"{bag}: {source.name} is not an MCAP file (no MCAP magic at "
                                "its start)")
        stream.seek(0)
        exact = _ExactReader(stream, size)
        # mcap declares IO[bytes] but only ever calls read(n), which _ExactReader has.
        reader = StreamReader(exact, emit_chunks=True, record_size_limit=size)  # type: ignore[arg-type]
        stopped = "at its end"
        try:
            for record in reader.records:
                # Parse a whole chunk before taking any of it; take() raises (KeyError) on a
                # message of an unknown channel, which also ends the readable part.
                for item in _chunk_records(record) if isinstance(record, Chunk) else [record]:
                    take(item)
        except UnsupportedCompressionError as exc:
            raise RecoveryError(f"{bag}: cannot read {source.name}: {exc}") from exc
        except Exception as exc:
            # The damaged or missing tail, whatever the error: keep everything before it.
            stopped = f"at byte {size - exact.left} of {size}: {type(exc).__name__}: {exc}"
    return topics, messages, stopped


def _existing_recovery(bag: Path, out: Path) -> tuple[RecoveryReport, str | None]:
    """Report on an output folder that exists already (with the run id of its spec message),
    with the source state it was recovered from (``None`` for a recovery that did not record
    it), or raise if it is not a finished recovery.

    Finished means: a complete bag (``metadata.yaml``, opens with ``rosbags``) whose metadata
    says it was recovered from this very bag. Anything else (a half-written folder, another bag)
    is the user's to remove: recovery never deletes or overwrites it.
    """
    from rosbags.rosbag2 import Reader

    remove = "remove it (or choose another output) and recover again"
    if not out.is_dir():
        raise RecoveryError(f"{bag}: output {out} exists and is not a bag folder; {remove}")
    if not (out / "metadata.yaml").exists():
        raise RecoveryError(f"{bag}: output {out} exists but is not a complete bag (no "
                            f"metadata.yaml); {remove}")
    try:
        with Reader(out) as reader:
            count = reader.message_count
            custom = getattr(getattr(reader.storage, "metadata", None), "custom", None) or {}
            specs = [c for c in reader.connections if c.topic == SPEC_TOPIC]
            run_id = None  # (no connections would read every message)
            if specs:
                run_id = next((spec_run_id(raw) for _, _, raw in
                               reader.messages(connections=specs)), None)
    except Exception as exc:
        raise RecoveryError(f"{bag}: output {out} exists but does not open as a bag ({exc}); "
                            f"{remove}") from exc
    if custom.get(RECOVERED_FROM_KEY) != str(bag.resolve()):
        raise RecoveryError(f"{bag}: output {out} exists and is not a recovery of this bag; "
                            f"{remove}")
    state = custom.get(RECOVERED_STATE_KEY)
    return (RecoveryReport(bag, out, count, already=True, run_id=run_id),
            None if state is None else str(state))


def _live_warnings(bag: Path, source: Path, first: os.stat_result) -> list[str]:
    """Why ``bag`` may still be being written (empty: it looks finished or abandoned).

    ``first`` is the source's stat taken before it was read (the second look is after reading
    it); a live lock, growth between the looks, or (without a lock, or with a lock of another
    host) no ``metadata.yaml`` and a modification less than :data:`RECENT_S` ago are signs of
    a writer. A lock whose process is dead says the writer has gone.
    """
    warnings = []
    alive = writer_alive(bag)
    complete = (bag / "metadata.yaml").exists()
    if alive is not None and alive != "unknown":
        warnings.append(alive)
    lock_says_dead = alive is None and (bag / LOCK_NAME).exists()
    try:
        now = source.stat()
    except OSError:
        now = first
    if (now.st_size, now.st_mtime_ns) != (first.st_size, first.st_mtime_ns):
        warnings.append(f"{source.name} changed while it was read ({first.st_size} -> "
                        f"{now.st_size} bytes)")
    elif not complete and not lock_says_dead and not warnings:
        age = time.time() - now.st_mtime
        if age < RECENT_S:
            warnings.append(f"it has no metadata.yaml and {source.name} was modified {age:.1f} s "
                            "ago")
    if warnings:
        warnings = [f"{bag} may still be being recorded ({'; '.join(warnings)}): this recovery "
                    "is a snapshot of it; stop its recorder, then run the recovery again (it "
                    "redoes a recovery whose source has changed)"]
    return warnings


def _fsync(path: Path) -> None:
    """Push a file, or (where the file system allows it) a folder, to disk.

    So that the rename into place never publishes a bag whose data is not on disk yet.
    """
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:
        if not path.is_dir():
            raise
    finally:
        os.close(fd)


def recover_bag(bag: Path, out: Path | None = None, overwrite: bool = False) -> RecoveryReport:
    """Rebuild a complete bag from the readable part of a bag whose writer died.

    Reads the MCAP file of ``bag`` record by record and keeps every message before the first
    damaged or missing record (whole chunks only: a truncated chunk is dropped entirely), then
    writes them, in time order, into a new complete bag at ``out`` (default:
    ``<bag>-recovered``). A bag that is complete already is copied the same way.

    Safe to repeat and to interrupt: the new bag is written into a hidden temporary sibling of
    ``out`` and renamed into place only once complete, so ``out`` either does not exist or is
    whole. If ``out`` exists already and is an earlier recovery of ``bag`` taken from the
    ``.mcap`` as it is now (same size and modification time), it is left as it is and the
    report says ``already=True``; an earlier recovery of another state of the ``.mcap`` (or one
    that did not record it) is stale: it is recovered again and replaced, unless the new
    recovery holds fewer messages (then nothing is replaced and :class:`RecoveryError` says
    so). An earlier recovery of another run (its spec message's run id is not the bag's: a
    second recording at the same path) is no earlier state: :class:`RecoveryRefusedError`
    leaves it as it is. ``overwrite`` replaces an earlier recovery of ``bag`` in either case
    (the report's ``replaced_run`` names the other run). If ``out`` exists and is anything
    else, nothing is written, ``overwrite`` or not. (A recovery killed mid-way may leave a
    ``.<out name>.*.partial`` folder, never ``out``.) ``warnings`` in the report say when
    ``bag`` looks still being written.

    Raises :class:`RecoveryError`, and nothing else, for every failure: ``bag`` missing or not
    a folder, none or several ``.mcap`` files, not an MCAP file, no message readable, ``out``
    in the way, or the new bag not writable.
    """
    try:
        return _recover(Path(bag), Path(out) if out is not None else Path(f"{bag}-recovered"),
                        overwrite)
    except RecoveryError:
        raise
    except Exception as exc:  # anything unforeseen still reaches the caller as a RecoveryError
        raise RecoveryError(f"{bag}: recovery failed: {type(exc).__name__}: {exc}") from exc


def _recover(bag: Path, out: Path, overwrite: bool = False) -> RecoveryReport:
    """:func:`recover_bag`, raising :class:`RecoveryError` for every failure it foresees."""
    if not bag.is_dir():
        what = "does not exist" if not bag.exists() else "is not a bag folder"
        raise RecoveryError(f"{bag}: {what}")
    if out.resolve() == bag.resolve():
        raise RecoveryError(f"{bag}: the output must be another folder than the bag itself")
    try:
        source = mcap_file(bag)
    except FileNotFoundError as exc:
        raise RecoveryError(str(exc)) from None
    try:
        first = source.stat()
    except OSError as exc:
        raise RecoveryError(f"{bag}: cannot read {source.name}: {exc}") from exc
    state = f"{first.st_size}:{first.st_mtime_ns}"
    stale: RecoveryReport | None = None
    if out.exists() or out.is_symlink():
        existing, recorded = _existing_recovery(bag, out)
        if recorded == state:
            warnings = _live_warnings(bag, source, first)
            return RecoveryReport(bag, out, existing.messages, already=True,
                                  warnings=tuple(warnings), run_id=existing.run_id)
        stale = existing

    topics, messages, stopped = _read_mcap(bag, source)
    warnings = _live_warnings(bag, source, first)
    if not messages:
        raise RecoveryError(f"{bag}: nothing to recover: no complete message in {source.name} "
                            f"(reading stopped {stopped})")
    run_id = next((spec_run_id(data) for topic, _, data in messages if topic == SPEC_TOPIC),
                  None)
    # A later state of a recording holds all the earlier one held, its spec message included:
    # another run id (or none where the earlier one had one) is another recording.
    other_run = stale is not None and stale.run_id is not None and run_id != stale.run_id
    if stale is not None and other_run and not overwrite:
        now = f"run {run_id}" if run_id is not None else "a recording without a spec message"
        raise RecoveryRefusedError(
            f"{bag}: output {out} holds the recovery of run {stale.run_id} ({stale.messages} "
            f"messages) and {bag} now holds {now}: another recording at the same path, not a "
            f"later state of it; {out} is left as it is: recover with --overwrite to replace "
            "it, or choose another output")
    if stale is not None and len(messages) < stale.messages and not overwrite:
        raise RecoveryError(
            f"{bag}: output {out} is an earlier recovery of this bag ({stale.messages} messages) "
            f"and {source.name} has changed since, but now yields only {len(messages)} messages "
            f"(reading stopped {stopped}): {out} is left as it is; remove it, choose another "
            "output or recover with --overwrite to recover what the bag holds now")

    staging: Path | None = None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial",
                                        dir=out.parent))
        staged = staging / out.name  # so the .mcap inside is named after ``out``
        writer = BagWriter(staged, tuple(TopicSpec(name, t) for name, t in topics.items()))
        writer.writer.set_custom_data(RECOVERED_FROM_KEY, str(bag.resolve()))
        writer.writer.set_custom_data(RECOVERED_STATE_KEY, state)
        for topic, stamp, data in sorted(messages, key=lambda m: m[1]):  # stable: ties keep order
            writer.write(topic, stamp, data)
        writer.close()
        for path in staged.iterdir():
            _fsync(path)
        _fsync(staged)
        if stale is not None:
            # Swap: the stale recovery moves into the staging folder (deleted below) and the
            # new one into place; ``out`` is missing only between the two renames.
            os.rename(out, staging / f"{out.name}.stale")
        os.rename(staged, out)  # atomic: ``out`` appears complete or not at all
        _fsync(out.parent)
    except Exception as exc:
        moved = staging / f"{out.name}.stale" if staging is not None else None
        if moved is not None and moved.exists() and not out.exists():
            os.rename(moved, out)  # put the earlier recovery back
        raise RecoveryError(f"{bag}: cannot write the recovered bag {out}: {exc}") from exc
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
    return RecoveryReport(bag, out, len(messages), warnings=tuple(warnings),
                          replaced=None if stale is None else stale.messages, run_id=run_id,
                          replaced_run=stale.run_id if stale is not None and other_run else None)
