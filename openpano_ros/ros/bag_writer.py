"""rosbag2 writer as ``ros2 bag record`` writes on Jazzy: MCAP (default) or sqlite3, serialized messages in.

Per topic: the message definition, its RIHS01 type hash and the offered QoS profiles in the rosbag2
YAML form (MCAP channel metadata ``offered_qos_profiles`` / ``topic_type_hash``, sqlite3 ``topics``
table); ``metadata.yaml`` (version 9, ``ros_distro: jazzy``), and in MCAP also the ``rosbag2`` metadata
record. The messages come as CDR bytes (``conversions.serialize_*``).

Written for being cut off: ``metadata.yaml`` is written at the start and rewritten (atomically) as
the bag grows; MCAP chunks reach the file (unbuffered) as they fill or at ``flush()``, sqlite3 commits
every message to its write-ahead log. After SIGKILL the bag holds every flushed chunk and
``bag_io``'s torn-bag reader reads it (``openpano reindex`` completes it for every reader); after a
write error (disk full) ``close()`` cuts the MCAP back to its last complete chunk and writes the
summary and footer, so the bag is complete with every chunk written before the error.
"""
from __future__ import annotations

import os
import sqlite3
import struct
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import yaml

ROS_DISTRO = 'jazzy'
METADATA_VERSION = 9  # rosbag2 on Jazzy
SQLITE_SCHEMA_VERSION = 4
MCAP_MAGIC = b'\x89MCAP0\r\n'
MCAP_CHUNK_SIZE = 768 * 1024  # rosbag2_storage_mcap's default chunk size
METADATA_PERIOD_S = 1.0  # metadata.yaml is rewritten at most this often while the bag grows
INFINITE = {'sec': 9223372036, 'nsec': 854775807}  # rmw's infinite duration, as ros2 bag records it


@dataclass(frozen=True)
class QosProfile:
    """The offered QoS of a publisher (names as rosbag2 writes them)."""

    reliability: str = 'reliable'  # reliable | best_effort
    durability: str = 'volatile'  # volatile | transient_local
    depth: int = 10
    history: str = 'keep_last'

    def as_dict(self) -> dict:
        return {'history': self.history, 'depth': int(self.depth), 'reliability': self.reliability,
                'durability': self.durability, 'deadline': dict(INFINITE), 'lifespan': dict(INFINITE),
                'liveliness': 'automatic', 'liveliness_lease_duration': dict(INFINITE),
                'avoid_ros_namespace_conventions': False}


def qos_yaml(profiles: list[QosProfile]) -> str:
    """The ``offered_qos_profiles`` string of MCAP channels and sqlite3 topics."""
    return yaml.safe_dump([p.as_dict() for p in profiles], sort_keys=False).strip() if profiles else ''


@dataclass
class Topic:
    """A topic of the bag; `id` is its MCAP channel / sqlite3 topic id."""

    id: int
    name: str
    msgtype: str
    qos: list[QosProfile]
    type_hash: str
    msgdef: str
    count: int = 0


def _string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack('<I', len(raw)) + raw


def _string_map(items: dict[str, str]) -> bytes:
    body = b''.join(_string(k) + _string(v) for k, v in sorted(items.items()))
    return struct.pack('<I', len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack('<BQ', opcode, len(body)) + body


class _McapStorage:
    """MCAP data section, chunked and indexed, with the summary and footer written on close."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.file = open(path, 'xb', buffering=0)  # noqa: SIM115 (open for the writer's life) - what was emitted stays
        self.crc = 0  # data-section CRC over everything written before DataEnd
        self.schemas: dict[str, int] = {}
        self.schema_records: list[bytes] = []
        self.channel_records: list[bytes] = []
        self.chunk_indexes: list[bytes] = []
        self.counts: dict[int, int] = {}  # messages in complete chunks, per channel
        self.start, self.end = 2**64 - 1, 0  # of the messages in complete chunks
        self.complete, self.complete_crc = 0, 0  # file offset after the last complete record, the CRC there
        self.failed = False  # a write failed: the file is valid up to `complete`
        self._new_chunk()
        self._emit(MCAP_MAGIC + _record(0x01, _string('ros2') + _string(f'openpano_ros; rosbag2 {ROS_DISTRO}')))
        self._completed()

    def _emit(self, data: bytes) -> None:
        view = memoryview(data)
        try:
            while view:
                view = view[self.file.write(view):]
        except BaseException:
            self.failed = True
            raise
        self.crc = zlib.crc32(data, self.crc)

    def _new_chunk(self) -> None:
        self.chunk = bytearray()
        self.chunk_index: dict[int, list[tuple[int, int]]] = {}
        self.chunk_start, self.chunk_end = 2**64 - 1, 0

    @property
    def messages(self) -> int:
        return sum(self.counts.values())

    def add_topic(self, topic: Topic) -> None:
        if topic.msgtype not in self.schemas:
            self.schemas[topic.msgtype] = len(self.schemas) + 1
            self.schema_records.append(_record(0x03, struct.pack('<H', self.schemas[topic.msgtype])
                                               + _string(topic.msgtype) + _string('ros2msg')
                                               + _string(topic.msgdef)))
            self._emit(self.schema_records[-1])
        metadata = {'offered_qos_profiles': qos_yaml(topic.qos), 'topic_type_hash': topic.type_hash}
        self.channel_records.append(_record(0x04, struct.pack('<HH', topic.id, self.schemas[topic.msgtype])
                                            + _string(topic.name) + _string('cdr') + _string_map(metadata)))
        self._emit(self.channel_records[-1])
        self.counts[topic.id] = 0
        self._completed()

    def write(self, topic: Topic, log_ns: int, data: bytes) -> None:
        self.chunk_index.setdefault(topic.id, []).append((log_ns, len(self.chunk)))
        self.chunk += struct.pack('<BQHIQQ', 0x05, 22 + len(data), topic.id, topic.count, log_ns, log_ns)
        self.chunk += data
        self.chunk_start, self.chunk_end = min(self.chunk_start, log_ns), max(self.chunk_end, log_ns)
        if len(self.chunk) >= MCAP_CHUNK_SIZE:
            self.flush()

    def flush(self) -> None:
        """Write the pending chunk (its records, message indexes; the chunk index kept for the summary)."""
        if not self.chunk or self.failed:
            return
        chunk_offset = self.file.tell()
        records = bytes(self.chunk)
        self._emit(_record(0x06, struct.pack('<QQQI', self.chunk_start, self.chunk_end, len(records),
                                             zlib.crc32(records)) + _string('')
                           + struct.pack('<Q', len(records)) + records))
        chunk_length = self.file.tell() - chunk_offset
        index_offsets = {}
        for channel, entries in sorted(self.chunk_index.items()):
            index_offsets[channel] = self.file.tell()
            pairs = b''.join(struct.pack('<QQ', t, o) for t, o in entries)
            self._emit(_record(0x07, struct.pack('<HI', channel, len(pairs)) + pairs))
        index_length = self.file.tell() - chunk_offset - chunk_length
        offsets = b''.join(struct.pack('<HQ', c, o) for c, o in index_offsets.items())
        self.chunk_indexes.append(_record(0x08, struct.pack('<QQQQ', self.chunk_start, self.chunk_end, chunk_offset,
                                                            chunk_length) + struct.pack('<I', len(offsets)) + offsets
                                          + struct.pack('<Q', index_length) + _string('')
                                          + struct.pack('<QQ', len(records), len(records))))
        for channel, entries in self.chunk_index.items():
            self.counts[channel] += len(entries)
        self.start, self.end = min(self.start, self.chunk_start), max(self.end, self.chunk_end)
        self._completed()
        self._new_chunk()

    def _completed(self) -> None:
        self.complete, self.complete_crc = self.file.tell(), self.crc

    def close(self, metadata_text) -> None:
        """Flush, then write the summary and footer; after a failed write, cut the file back to its last
        complete chunk first (and there again when the summary does not fit either)."""
        error = None
        try:
            self.flush()
        except OSError as exc:  # raised once the bag is complete without the chunk
            error = exc
        if self.failed:
            os.ftruncate(self.file.fileno(), self.complete)
            self.file.seek(self.complete)
            self.crc, self.failed = self.complete_crc, False
        try:
            self._summary(metadata_text())
        except BaseException:
            os.ftruncate(self.file.fileno(), self.complete)
            raise
        finally:
            self.file.close()
        if error is not None:
            raise error

    def _summary(self, metadata_text: str) -> None:
        metadata_offset = self.file.tell()
        metadata = _record(0x0C, _string('rosbag2') + _string_map({'serialized_metadata': metadata_text,
                                                                  'ROS_DISTRO': ROS_DISTRO}))
        self._emit(metadata)
        self._emit(_record(0x0F, struct.pack('<I', self.crc)))
        summary_start = self.file.tell()
        channel_counts = b''.join(struct.pack('<HQ', c, n) for c, n in sorted(self.counts.items()))
        groups = [
            (0x03, self.schema_records), (0x04, self.channel_records),
            (0x0B, [_record(0x0B, struct.pack('<QHIIIIQQ', self.messages, len(self.schema_records),
                                              len(self.channel_records), 0, 1, len(self.chunk_indexes),
                                              min(self.start, self.end), self.end)
                            + struct.pack('<I', len(channel_counts)) + channel_counts)]),
            (0x08, self.chunk_indexes),
            (0x0D, [_record(0x0D, struct.pack('<QQ', metadata_offset, len(metadata)) + _string('rosbag2'))]),
        ]
        summary = bytearray()
        offsets = []
        for opcode, records in groups:
            if records:
                offsets.append((opcode, summary_start + len(summary), sum(len(r) for r in records)))
                summary += b''.join(records)
        summary_offset_start = summary_start + len(summary)
        for opcode, offset, length in offsets:
            summary += _record(0x0E, struct.pack('<BQQ', opcode, offset, length))
        footer_head = struct.pack('<BQQQ', 0x02, 20, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(bytes(summary) + footer_head)
        self._emit(bytes(summary) + footer_head + struct.pack('<I', summary_crc) + MCAP_MAGIC)


class _Sqlite3Storage:
    """rosbag2's sqlite3 schema (version 4); every message committed to the write-ahead log."""

    SCHEMA = """
    CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
    CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
    CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
                        serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL,
                        type_description_hash TEXT NOT NULL);
    CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL, encoding TEXT NOT NULL,
                                     encoded_message_definition TEXT NOT NULL, type_description_hash TEXT NOT NULL);
    CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
                          data BLOB NOT NULL);
    CREATE INDEX timestamp_idx ON messages (timestamp ASC);
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        self.db.execute('PRAGMA journal_mode=WAL')  # rosbag2's "resilient" preset
        self.db.execute('PRAGMA synchronous=NORMAL')
        self.db.executescript(self.SCHEMA)
        self.db.execute('INSERT INTO schema VALUES (?, ?)', (SQLITE_SCHEMA_VERSION, ROS_DISTRO))
        self.types: set[str] = set()
        self.start, self.end = 2**64 - 1, 0
        self.checkpointed = time.monotonic()

    def add_topic(self, topic: Topic) -> None:
        if topic.msgtype not in self.types:
            self.types.add(topic.msgtype)
            self.db.execute('INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition, '
                            'type_description_hash) VALUES (?, ?, ?, ?)',
                            (topic.msgtype, 'ros2msg', topic.msgdef, topic.type_hash))
        self.db.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?, ?)',
                        (topic.id, topic.name, topic.msgtype, 'cdr', qos_yaml(topic.qos), topic.type_hash))

    def write(self, topic: Topic, log_ns: int, data: bytes) -> None:
        self.db.execute('INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)', (topic.id, log_ns, data))
        self.start, self.end = min(self.start, log_ns), max(self.end, log_ns)

    def flush(self) -> None:
        """Every message is committed already; at most every METADATA_PERIOD_S the write-ahead log goes
        into the main file too, for readers that open it immutable (as rosbags does)."""
        if time.monotonic() - self.checkpointed >= METADATA_PERIOD_S:
            self.db.execute('PRAGMA wal_checkpoint(PASSIVE)')
            self.checkpointed = time.monotonic()

    def close(self, metadata_text) -> None:
        try:
            self.db.execute('INSERT INTO metadata (metadata_version, metadata) VALUES (?, ?)',
                            (METADATA_VERSION, metadata_text()))
            self.db.execute('PRAGMA journal_mode=DELETE')  # checkpoint: one self-contained .db3 file
        finally:
            self.db.close()


class BagWriter:
    """A new rosbag2 folder ``path`` (``<name>/<name>.mcap`` or ``.db3`` and ``metadata.yaml``).

    ``add_topic`` once per topic, then ``write(topic, log time ns, CDR bytes)``, ``flush()`` where what
    was written must reach the file (a replay's group); ``close`` completes the bag, also after a write
    error. One thread writes (sqlite3 connections belong to the thread that made them).
    """

    def __init__(self, path: str | Path, storage: str = 'mcap') -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path, self.storage = Path(path), storage
        if storage not in ('mcap', 'sqlite3'):
            raise ValueError(f'bag storage must be mcap or sqlite3, got {storage!r}')
        if self.path.exists():
            raise ValueError(f'output {self.path} exists already (rosbag2 writers do not overwrite)')
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.path.mkdir(parents=True)
        self.file = self.path / f'{self.path.name}.{"mcap" if storage == "mcap" else "db3"}'
        self._store = _McapStorage(self.file) if storage == 'mcap' else _Sqlite3Storage(self.file)
        self.topics: dict[str, Topic] = {}
        self.closed = False
        self._metadata_at = 0.0
        self.write_metadata()

    def add_topic(self, name: str, msgtype: str, qos: QosProfile | list[QosProfile] | None = None,
                  msgdef: str | None = None, type_hash: str | None = None) -> Topic:
        """Register a topic (its definition and RIHS01 hash from the Jazzy typestore unless given)."""
        if name in self.topics:
            raise ValueError(f'bag {self.path}: topic {name} added twice')
        if msgdef is None:
            msgdef, _ = self.typestore.generate_msgdef(msgtype, ros_version=2)
        profiles = qos if isinstance(qos, list) else [qos or QosProfile()]
        topic = Topic(len(self.topics) + 1, name, msgtype, profiles, type_hash or self.typestore.hash_rihs01(msgtype),
                      msgdef)
        self._store.add_topic(topic)
        self.topics[name] = topic
        self.write_metadata()
        return topic

    def write(self, topic: Topic, log_ns: int, data: bytes) -> None:
        self._store.write(topic, int(log_ns), data)
        topic.count += 1

    def flush(self) -> None:
        """What was written reaches the file (MCAP: as one chunk); metadata.yaml follows, at most every
        METADATA_PERIOD_S."""
        self._store.flush()
        if time.monotonic() - self._metadata_at >= METADATA_PERIOD_S:
            self.write_metadata()

    def write_metadata(self) -> None:
        """metadata.yaml of what the storage file holds now, replacing the previous one atomically."""
        tmp = self.path / 'metadata.yaml.tmp'
        tmp.write_text(yaml.safe_dump(self.metadata(), sort_keys=False), encoding='utf-8')
        tmp.replace(self.path / 'metadata.yaml')
        self._metadata_at = time.monotonic()

    def _held(self) -> tuple[dict[int, int], int, int]:
        """(messages per topic id, first and last log time) of what the storage file holds."""
        store = self._store  # MCAP: its complete chunks; sqlite3: every message, each committed
        mcap = isinstance(store, _McapStorage)
        counts = dict(store.counts) if mcap else {t.id: t.count for t in self.topics.values()}
        return (counts, store.start, store.end) if sum(counts.values()) else (counts, 0, 0)

    def metadata(self) -> dict:
        """``metadata.yaml`` of what the storage file holds (MCAP: its complete chunks)."""
        counts, start_ns, end_ns = self._held()
        count = sum(counts.values())
        topics = [{'topic_metadata': {'name': t.name, 'type': t.msgtype, 'serialization_format': 'cdr',
                                      'offered_qos_profiles': [q.as_dict() for q in t.qos],
                                      'type_description_hash': t.type_hash},
                   'message_count': counts.get(t.id, 0)} for t in self.topics.values()]

        def span() -> dict:  # fresh dicts each time: YAML would write anchors for shared ones
            return {'starting_time': {'nanoseconds_since_epoch': start_ns},
                    'duration': {'nanoseconds': end_ns - start_ns}}
        return {'rosbag2_bagfile_information': {
            'version': METADATA_VERSION, 'storage_identifier': self.storage, **span(), 'message_count': count,
            'topics_with_message_count': topics, 'compression_format': '', 'compression_mode': '',
            'relative_file_paths': [self.file.name],
            'files': [{'path': self.file.name, **span(), 'message_count': count}],
            'custom_data': {}, 'ros_distro': ROS_DISTRO}}

    def close(self) -> None:
        """Finish the storage file and write metadata.yaml (the bag is complete from here on; after a
        write error with what the file held before it)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._store.close(lambda: yaml.safe_dump(self.metadata(), sort_keys=False))
        finally:
            self.write_metadata()
