"""rosbag2 storage, message by message: MCAP and SQLite3 files, split bags, zstd (file or message mode).

rosbags' own reader opens a bag whole or not at all. This one reads as far as a bag allows and
says what it lost:
- message types come from the bag's own definitions, parsed only for the topics that are read
  (a service event or an unparseable definition elsewhere in the bag does not matter); a topic
  whose definition is empty (rosbag2 records that when it had none) falls back to its ROS distro;
- topics and counts come from the files themselves, never from metadata.yaml's counts;
- a corrupt MCAP chunk is a `Damage` (its time span and topics) to skip, or an error, per
  `on_corrupt`; `salvage` reads each file front to back and stops quietly at the first damage
  (a cut-off end, a missing split file, a malformed SQLite page).
Every scan of a bag reads the same messages in the same order, damage included.
"""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from arpctl.util.errors import DataError

SERVICE_EVENT_SUFFIX = "/_service_event"
SALVAGE_HINT = "--salvage converts what precedes the damage"
STORAGE_OF_SUFFIX = {".mcap": "mcap", ".db3": "sqlite3"}


def is_service_event(topic: str, msgtype: str) -> bool:
    """rosbag2's test for service introspection topics: the name and the */srv/*_Event type."""
    return topic.endswith(SERVICE_EVENT_SUFFIX) and "/srv/" in msgtype and msgtype.endswith("_Event")


class BagError(DataError):
    """A bag that cannot be read; `salvageable` when --salvage would convert what precedes it."""

    def __init__(self, message: str, salvageable: bool = False):
        super().__init__(message)
        self.salvageable = salvageable


@dataclass(frozen=True)
class Damage:
    """Messages a bag lost: in [start_ns, end_ns] on `topics` (None: every topic), or all after start_ns."""

    file: str
    error: str
    start_ns: int | None = None
    end_ns: int | None = None
    topics: frozenset[str] | None = None
    to_end: bool = False            # nothing after it was read (a cut-off file, a missing one)


@dataclass
class _Layout:
    storage: str                    # "mcap" or "sqlite3"
    files: list[Path]
    compression: str | None = None  # None, "file" or "message" (zstd)
    distro: str | None = None
    metadata: dict = field(default_factory=dict)


def _layout(bag: Path, salvage: bool) -> _Layout:
    if bag.is_file():
        storage = STORAGE_OF_SUFFIX.get(bag.suffix)
        if storage is None:
            raise BagError(f"{bag}: expected a .mcap or .db3 file, or a rosbag2 folder")
        return _Layout(storage, [bag])
    meta = _metadata(bag)
    if meta is None:
        files = sorted(p for p in bag.iterdir() if p.suffix in STORAGE_OF_SUFFIX)
        if not salvage or not files:
            raise BagError(f"{bag}: metadata.yaml is not readable rosbag2 metadata", salvageable=bool(files))
        return _Layout(STORAGE_OF_SUFFIX[files[0].suffix], files)
    storage = meta.get("storage_identifier")
    if storage not in ("mcap", "sqlite3"):
        raise BagError(f"{bag}/metadata.yaml: storage_identifier {storage!r}, expected 'mcap' or 'sqlite3'")
    mode = str(meta.get("compression_mode") or "").lower()
    compression = mode if mode in ("file", "message") else None
    if compression and meta.get("compression_format") != "zstd":
        raise BagError(f"{bag}/metadata.yaml: compression_format {meta.get('compression_format')!r} "
                       f"is not supported (expected zstd)")
    files = [bag / Path(p).name for p in meta.get("relative_file_paths") or []]
    if not files:
        raise BagError(f"{bag}/metadata.yaml: relative_file_paths lists no files")
    return _Layout(storage, files, compression, meta.get("ros_distro"), meta)


def _metadata(bag: Path) -> dict | None:
    from ruamel.yaml import YAML

    try:
        data = YAML(typ="safe").load((bag / "metadata.yaml").read_text())
        info = data["rosbag2_bagfile_information"]
        return info if isinstance(info, dict) else None
    except Exception:  # noqa: BLE001 - damaged metadata is a damaged bag: None, the caller decides
        return None


class Bag:
    """One rosbag2 bag (a folder or a bare .mcap/.db3). `topics`: topic -> type, from the files."""

    def __init__(self, path: Path, *, salvage: bool = False, on_corrupt: str = "stop"):
        self.path, self.salvage, self.on_corrupt = Path(path), salvage, on_corrupt
        self.layout = _layout(self.path, salvage)
        self.topics: dict[str, str] = {}
        self.definitions: dict[str, tuple[str, str]] = {}    # msgtype -> (encoding, text)
        self.damage: list[Damage] = []                       # from the last scan
        self.messages_read = 0                               # every message the last scan passed over
        self.last_ns: int | None = None                      # the latest log time it passed over
        self.bytes_dropped = 0
        self._stores: dict[str, Any] = {}
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._cut_bytes = 0                                  # SQLite3 bytes missing at the ends of files
        self._zstd = None
        self._files = self._storage_files()
        self._read_topics()

    # -- files ---------------------------------------------------------------------------------
    def _storage_files(self) -> list[Path]:
        present = []
        for i, path in enumerate(self.layout.files):
            if not path.is_file():
                if not self.salvage:
                    raise BagError(f"{self.path}: {path.name} (listed in metadata.yaml) is missing",
                                   salvageable=i > 0)
                self._missing = Damage(path.name, "file missing", to_end=True)
                break
            present.append(path)
        else:
            self._missing = None
        if self.layout.compression == "file":
            present = [self._decompressed(p) for p in present]
        if self.layout.storage == "sqlite3":
            present = [self._whole_sqlite(p) for p in present]
        return present

    def _whole_sqlite(self, path: Path) -> Path:
        """A cut-off SQLite3 file is refused, or (salvage) read from a copy padded to its full size.

        SQLite reads nothing, not even its schema, from a file shorter than its header says; with
        the missing pages zero-filled it reads every row up to the first lost page.
        """
        import struct

        size = path.stat().st_size
        with open(path, "rb") as f:
            header = f.read(100)
        if len(header) < 100 or not header.startswith(b"SQLite format 3\x00"):
            raise BagError(f"{path}: not an SQLite3 file", salvageable=False)
        page = struct.unpack(">H", header[16:18])[0]
        expected = (65536 if page == 1 else page) * struct.unpack(">I", header[28:32])[0]
        if size >= expected:
            return path
        if not self.salvage:
            raise BagError(f"{path}: cut off ({size} of the {expected} bytes its header gives)", salvageable=True)
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="arpctl-bag-")
        copy = Path(self._tmp.name) / path.name
        shutil.copyfile(path, copy)
        with open(copy, "r+b") as f:
            f.truncate(expected)  # zero-filled, sparse
        self._cut_bytes += expected - size
        return copy

    def _decompressed(self, path: Path) -> Path:
        import zstandard

        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="arpctl-bag-")
        out = Path(self._tmp.name) / path.name.removesuffix(".zstd")
        try:
            with open(path, "rb") as src, open(out, "wb") as dst:
                shutil.copyfileobj(zstandard.ZstdDecompressor().stream_reader(src), dst, 1 << 20)
        except zstandard.ZstdError as err:
            if not self.salvage:
                raise BagError(f"{path}: not a readable zstd file ({err})", salvageable=True) from None
        return out

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    # -- topics and types ----------------------------------------------------------------------
    def _read_topics(self) -> None:
        for path in self._files:
            if self.layout.storage == "mcap":
                self._mcap_topics(path)
            else:
                self._sqlite_topics(path)

    def _mcap_topics(self, path: Path) -> None:
        summary = _mcap_summary(path)
        if summary is None:
            if not self.salvage:
                raise BagError(f"{path}: cut off (no summary at its end: the recording did not close it)",
                               salvageable=True)
            return  # salvage learns the topics while reading
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            self._add_topic(channel.topic, schema)

    def _add_topic(self, topic: str, schema) -> None:
        name = schema.name if schema else "?"
        self.topics.setdefault(topic, name)
        if schema is not None and name not in self.definitions:
            self.definitions[name] = (schema.encoding, schema.data.decode("utf-8", "replace"))

    def _sqlite_topics(self, path: Path) -> None:
        try:
            with contextlib.closing(_sqlite_open(path)) as db:
                tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                if not {"messages", "topics"} <= tables:
                    raise BagError(f"{path}: not a rosbag2 SQLite3 file (no messages and topics tables)")
                for topic, msgtype in db.execute("SELECT name, type FROM topics ORDER BY id"):
                    self.topics.setdefault(topic, msgtype)
                if "message_definitions" in tables:
                    for msgtype, encoding, text in db.execute(
                            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"):
                        self.definitions.setdefault(msgtype, (encoding or "", text or ""))
        except sqlite3.DatabaseError as err:
            raise BagError(f"{path}: not a readable SQLite3 file ({err})", salvageable=True) from None

    @property
    def service_event_topics(self) -> list[str]:
        return sorted(t for t, m in self.topics.items() if is_service_event(t, m))

    def _store(self, topic: str):
        """A typestore for one topic's type: the bag's definition, else its ROS distro's."""
        store = self._stores.get(topic)
        if store is not None:
            return store
        from rosbags.typesys import Stores, TypesysError, get_types_from_idl, get_types_from_msg, get_typestore

        msgtype = self.topics[topic]
        encoding, text = self.definitions.get(msgtype, ("", ""))
        try:
            if encoding == "ros2msg" and text.strip():
                types = get_types_from_msg(text, msgtype)
            elif encoding == "ros2idl" and text.strip():
                types = {}
                sep = "=" * 80 + "\n"
                for part in (text.split(sep)[1:] if text.startswith(sep) else [text]):
                    types.update(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
            else:
                types = None
            if types is None:  # no definition recorded: the distro's (Humble when the bag does not say)
                distro = f"ROS2_{(self.layout.distro or 'humble').upper()}"
                store = get_typestore(getattr(Stores, distro, Stores.ROS2_HUMBLE))
            else:
                store = get_typestore(Stores.EMPTY)
                store.register(types)
        except (TypesysError, ValueError, KeyError) as err:
            raise DataError(f"{self.path}: {topic}: cannot parse the bag's definition of {msgtype} ({err})") from None
        if msgtype not in store.fielddefs:
            raise DataError(f"{self.path}: {topic}: the bag has no definition of {msgtype}, and ROS 2 "
                            f"{self.layout.distro or 'humble'} does not define it")
        self._stores[topic] = store
        return store

    def decode(self, topic: str, raw: bytes) -> Any:
        """The message, deserialized; DataError (naming the topic) when its bytes do not parse."""
        store = self._store(topic)
        try:
            return store.deserialize_cdr(raw, self.topics[topic])
        except Exception as err:  # noqa: BLE001 - garbage bytes fail in many ways inside the deserializer
            raise CorruptMessage(f"{self.path}: {topic}: a message does not deserialize as "
                                 f"{self.topics[topic]} ({type(err).__name__})") from None

    # -- messages ------------------------------------------------------------------------------
    def scan(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, raw CDR) of those topics, file by file, in each file's stored order."""
        self.damage, self.messages_read, self.bytes_dropped, self.last_ns = [], 0, self._cut_bytes, None
        for path in self._files:
            before = len(self.damage)
            if self.layout.storage == "mcap":
                yield from self._mcap_messages(path, topics)
            else:
                yield from self._sqlite_messages(path, topics)
            if any(d.to_end for d in self.damage[before:]):
                return
        if self._missing is not None:
            self.damage.append(self._missing)

    def _message_data(self, data: bytes) -> bytes:
        if self.layout.compression != "message":
            return data
        if self._zstd is None:
            import zstandard

            self._zstd = zstandard.ZstdDecompressor()
        import zstandard

        try:  # a streaming decompressor: a frame need not record its content size
            return self._zstd.decompressobj().decompress(data)
        except zstandard.ZstdError:
            return b""  # deserializes as nothing: a corrupt message, handled as on_corrupt says

    def _mcap_messages(self, path: Path, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        summary = None if self.salvage else _mcap_summary(path)
        if summary is None or not summary.chunk_indexes:
            yield from self._mcap_front_to_back(path, topics)
            return
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk, Message
        from mcap.stream_reader import breakup_chunk

        channels = {cid: c.topic for cid, c in summary.channels.items()}
        wanted = {cid for cid, topic in channels.items() if topic in topics}
        with open(path, "rb") as f:
            for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                held = set(index.message_index_offsets)
                if held and not held & wanted:
                    continue
                try:
                    f.seek(index.chunk_start_offset + 1 + 8)  # past the record's opcode and length
                    records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
                except Exception as err:  # noqa: BLE001 - a damaged chunk fails in zstd, lz4, crc or parsing
                    self._corrupt_chunk(path, index, {channels.get(c, "?") for c in held} or None, err)
                    continue
                self._passed(index.message_end_time, sum(isinstance(r, Message) for r in records))
                for record in records:
                    if isinstance(record, Message):
                        if record.channel_id in wanted:
                            yield channels[record.channel_id], record.log_time, self._message_data(record.data)

    def _passed(self, t_ns: int | None, messages: int = 1) -> None:
        self.messages_read += messages
        if t_ns is not None and messages:
            self.last_ns = t_ns if self.last_ns is None else max(self.last_ns, t_ns)

    def _corrupt_chunk(self, path: Path, index, topics: set[str] | None, err: Exception) -> None:
        where = (f"{path}: chunk at byte {index.chunk_start_offset} "
                 f"({index.message_start_time / 1e9:.6f}..{index.message_end_time / 1e9:.6f} s)")
        why = f"{type(err).__name__}: {err}".strip().rstrip(":")
        if self.on_corrupt != "skip":
            raise BagError(f"{where} is corrupt ({why}); on_corrupt = \"skip\" in the recipe drops the "
                           f"frames it holds")
        self.damage.append(Damage(path.name, f"corrupt chunk at byte {index.chunk_start_offset} ({why})",
                                  index.message_start_time, index.message_end_time,
                                  frozenset(topics) if topics else None))

    def _mcap_front_to_back(self, path: Path, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        """Without the summary: record by record, stopping quietly at the first damage (salvage)."""
        from mcap.reader import NonSeekingReader

        size, good, last_ns = path.stat().st_size, 0, None
        with open(path, "rb") as f:
            try:
                for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                    good = f.tell()  # chunks are read whole before their messages come out: a chunk end
                    self._passed(message.log_time)
                    last_ns = message.log_time if last_ns is None else max(last_ns, message.log_time)
                    if channel.topic not in self.topics:
                        self._add_topic(channel.topic, schema)
                    if channel.topic in topics:
                        yield channel.topic, message.log_time, self._message_data(message.data)
                good = size
            except Exception as err:  # noqa: BLE001 - salvage means: keep what came before any failure
                if not self.salvage:
                    raise BagError(f"{path}: damaged at byte {f.tell()} ({type(err).__name__})",
                                   salvageable=True) from None
                self.damage.append(Damage(path.name, f"{type(err).__name__} {err}".strip(), last_ns, None,
                                          None, to_end=True))
        self.bytes_dropped += size - good

    def _sqlite_messages(self, path: Path, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        last_ns = None
        try:
            with contextlib.closing(_sqlite_open(path)) as db:
                ids = {i: t for i, t in db.execute("SELECT id, name FROM topics")}
                wanted = [i for i, t in ids.items() if t in topics]
                # insertion order (rowid): the order rosbag2 recorded, and no sort to pay for;
                # salvage passes over every row, to count what it recovered
                where = "" if self.salvage else f"WHERE topic_id IN ({','.join('?' * len(wanted))}) "
                rows = db.execute(f"SELECT topic_id, timestamp, data FROM messages {where}ORDER BY id",
                                  [] if self.salvage else wanted)
                for topic_id, t_ns, data in rows:
                    self._passed(t_ns)
                    last_ns = t_ns
                    topic = ids.get(topic_id)
                    if topic in topics:
                        yield topic, t_ns, self._message_data(data)
        except sqlite3.DatabaseError as err:
            if not self.salvage:
                raise BagError(f"{path}: {err} (the file is damaged)", salvageable=True) from None
            self.damage.append(Damage(path.name, f"SQLite3: {err}", last_ns, None, None, to_end=True))


class CorruptMessage(DataError):
    """A message whose bytes do not parse as its type."""


def _mcap_summary(path: Path):
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - no footer, bad magic, cut-off summary: all mean no usable summary
        return None


def _sqlite_open(path: Path) -> sqlite3.Connection:
    # read-only and immutable: never a journal or a lock beside someone's recording
    return sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro&immutable=1", uri=True)
