"""Reading what a cut-off rosbag2 recording holds: an MCAP without its summary or footer, or ending
inside a record; a sqlite3 file truncated or left with its write-ahead log; a folder without
``metadata.yaml``. Messages come in file order up to the last complete one, with a `Recovery`
saying how many there were, the last log time and why the file ended there.
"""
from __future__ import annotations

import shutil
import sqlite3
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path

from rosbags.interfaces import Connection, ConnectionExtRosbag2, MessageDefinition, MessageDefinitionFormat
from rosbags.rosbag2.storage_mcap import decompress

MCAP_MAGIC = b'\x89MCAP0\r\n'
MAX_CHUNK_BYTES = 1 << 31  # a larger declared chunk is taken for a corrupt length


@dataclass
class Recovery:
    """What a scan found: complete messages, the last log time (ns), why it ended early (None: complete)."""

    messages: int = 0
    last_ns: int | None = None
    torn: str | None = None


def _chunk_records(data: bytes, compression: str, size: int, crc: int) -> bytes:
    """A chunk's records, decompressed (rosbags' codecs) and checked against size and CRC."""
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f'chunk declares {size} uncompressed bytes')
    return decompress(data, compression, size, crc)


class _Fields:
    """Little-endian MCAP record fields with bounds checks (ValueError when short)."""

    def __init__(self, data: bytes | memoryview) -> None:
        self.data, self.pos = memoryview(data), 0

    def take(self, size: int) -> memoryview:
        if size < 0 or self.pos + size > len(self.data):
            raise ValueError('record shorter than its fields')
        self.pos += size
        return self.data[self.pos - size:self.pos]

    def unpack(self, fmt: str) -> tuple:
        return struct.unpack('<' + fmt, self.take(struct.calcsize('<' + fmt)))

    def string(self) -> str:
        return bytes(self.take(self.unpack('I')[0])).decode('utf-8', errors='replace')

    def string_map(self) -> dict[str, str]:
        inner = _Fields(self.take(self.unpack('I')[0]))
        out = {}
        while inner.pos < len(inner.data):
            key = inner.string()
            out[key] = inner.string()
        return out


def _records(data: memoryview):
    """(opcode, body) of the records packed in `data` (a chunk's records); ValueError when one is cut."""
    pos = 0
    while pos < len(data):
        if pos + 9 > len(data):
            raise ValueError('chunk ends inside a record header')
        opcode, length = struct.unpack_from('<BQ', data, pos)
        if pos + 9 + length > len(data):
            raise ValueError('chunk ends inside a record')
        yield opcode, data[pos + 9:pos + 9 + length]
        pos += 9 + length


class McapScan:
    """The schemas, channels and messages of an MCAP file read front to back, without its index."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[int, tuple[str, str]] = {}  # id -> (type name, definition)
        self.channels: dict[int, tuple[str, int, dict]] = {}  # id -> (topic, schema id, metadata)

    def _top_records(self, f, recovery: Recovery):
        size = self.path.stat().st_size
        if f.read(8) != MCAP_MAGIC:
            raise ValueError(f'{self.path} is not an MCAP file (no magic)')
        pos = 8
        while True:
            head = f.read(9)
            if len(head) < 9:
                recovery.torn = f'ends inside a record header at byte {pos}' if head else 'ends without a footer'
                return
            opcode, length = struct.unpack('<BQ', head)
            if opcode == 0x02:  # footer: the data section is complete
                return
            if opcode == 0x0F:  # DataEnd: what follows is the summary
                return
            if pos + 9 + length > size:
                recovery.torn = f'record at byte {pos} ends {pos + 9 + length - size} bytes past the end of the file'
                return
            yield opcode, f.read(length), pos
            pos += 9 + length

    def scan(self, recovery: Recovery, wanted: set[int] | None = None):
        """Yield (channel id, log time, data) of complete messages; fills `recovery` and the channels."""
        with open(self.path, 'rb') as f:
            for opcode, body, pos in self._top_records(f, recovery):
                if opcode == 0x06:
                    fields = _Fields(body)
                    _, _, usize, crc = fields.unpack('QQQI')
                    try:
                        compression = fields.string()
                        packed = fields.take(fields.unpack('Q')[0])
                        records = _chunk_records(bytes(packed), compression, usize, crc)
                        inner = list(_records(memoryview(records)))
                    except Exception as exc:  # a damaged chunk: the file is unusable from here
                        recovery.torn = f'chunk at byte {pos} is damaged ({exc})'
                        return
                    for inner_opcode, inner_body in inner:
                        yield from self._record(inner_opcode, inner_body, recovery, wanted)
                else:
                    yield from self._record(opcode, body, recovery, wanted)

    def _record(self, opcode: int, body, recovery: Recovery, wanted):
        fields = _Fields(body)
        if opcode == 0x03:
            schema_id, = fields.unpack('H')
            name, _encoding = fields.string(), fields.string()
            self.schemas[schema_id] = (name, bytes(fields.take(fields.unpack('I')[0])).decode(errors='replace'))
        elif opcode == 0x04:
            channel_id, schema_id = fields.unpack('HH')
            topic, _encoding = fields.string(), fields.string()
            self.channels[channel_id] = (topic, schema_id, fields.string_map())
        elif opcode == 0x05:
            channel_id, _, log_ns, _ = fields.unpack('HIQQ')
            recovery.messages += 1
            recovery.last_ns = log_ns
            if wanted is None or channel_id in wanted:
                yield channel_id, log_ns, bytes(fields.data[fields.pos:])

    def topics(self) -> list[tuple[int, str, str, str, str]]:
        """(id, topic, type, definition, RIHS01 hash) of every channel seen."""
        return [(cid, topic, *self.schemas.get(schema, ('', '')), meta.get('topic_type_hash', ''))
                for cid, (topic, schema, meta) in sorted(self.channels.items())]


class Sqlite3Scan:
    """The topics and messages (in insertion order) of a rosbag2 sqlite3 file that may be truncated:
    read from a copy zero-filled to the page count in its header, with its write-ahead log."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._tmp = tempfile.TemporaryDirectory(prefix='openpano-recover-')
        self.copy = Path(self._tmp.name) / path.name
        shutil.copyfile(path, self.copy)
        for suffix in ('-wal', '-shm'):
            if Path(f'{path}{suffix}').is_file():
                shutil.copyfile(f'{path}{suffix}', f'{self.copy}{suffix}')
        with open(self.copy, 'rb') as f:
            head = f.read(100)
        if len(head) < 100 or not head.startswith(b'SQLite format 3\0'):
            raise ValueError(f'{path} is not an sqlite3 file')
        page = struct.unpack('>H', head[16:18])[0]
        pages = struct.unpack('>I', head[28:32])[0]
        declared = (65536 if page == 1 else page) * pages
        self.short_by = max(0, declared - path.stat().st_size)
        if self.short_by:
            with open(self.copy, 'r+b') as f:
                f.truncate(declared)  # sparse zeros: the missing pages read as damaged, not absent
        self.db = sqlite3.connect(self.copy)
        rows = self.db.execute('SELECT id, name, type FROM topics ORDER BY id').fetchall()
        definitions = {}
        try:
            definitions = {t: (d, h) for t, d, h in self.db.execute(
                'SELECT topic_type, encoded_message_definition, type_description_hash FROM message_definitions')}
        except sqlite3.DatabaseError:
            pass  # older schema versions have none
        self._topics = [(i, name, msgtype, *definitions.get(msgtype, ('', ''))) for i, name, msgtype in rows]

    def topics(self) -> list[tuple[int, str, str, str, str]]:
        return self._topics

    def scan(self, recovery: Recovery, wanted: set[int] | None = None):
        last_id = 0
        try:
            for row_id, topic_id, log_ns, data in self.db.execute(
                    'SELECT id, topic_id, timestamp, data FROM messages ORDER BY id'):
                last_id = row_id
                recovery.messages += 1
                recovery.last_ns = log_ns
                if wanted is None or topic_id in wanted:
                    yield topic_id, log_ns, data
        except sqlite3.DatabaseError as exc:
            recovery.torn = f'damaged after message row {last_id} ({exc})'
            return
        if self.short_by:
            recovery.torn = f'file is {self.short_by} bytes shorter than its header says'

    def close(self) -> None:
        self.db.close()
        self._tmp.cleanup()


def storage_files(bag: Path) -> list[Path]:
    """The storage files of a bag: an .mcap / .db3 file itself, or those in a rosbag2 folder."""
    if bag.is_file():
        return [bag]
    return sorted(p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3') and p.is_file())


class RecoveredReader:
    """AnyReader's reading interface (connections, messages, deserialize) over storage files scanned
    front to back; `recovery` is filled by `open()` (a first pass that counts what is complete)."""

    is2 = True

    def __init__(self, bag: Path, typestore) -> None:
        self.bag, self.typestore = bag, typestore
        self.files = storage_files(bag)
        if not self.files:
            raise ValueError(f'{bag}: no .mcap or .db3 file to read')
        self.recovery = Recovery()
        self.connections: list[Connection] = []
        self._scans: list = []
        self._ids: dict[tuple[int, int], Connection] = {}

    def open(self) -> None:
        for k, path in enumerate(self.files):
            scan = McapScan(path) if path.suffix == '.mcap' else Sqlite3Scan(path)
            self._scans.append(scan)
            counts: dict[int, int] = {}
            for channel, _, _ in scan.scan(self.recovery):
                counts[channel] = counts.get(channel, 0) + 1
            if self.recovery.torn is not None:
                self.recovery.torn = f'{path.name}: {self.recovery.torn}'
            for cid, topic, msgtype, msgdef, digest in scan.topics():
                conn = Connection(id=len(self.connections) + 1, topic=topic, msgtype=msgtype,
                                  msgdef=MessageDefinition(MessageDefinitionFormat.MSG, msgdef), digest=digest,
                                  msgcount=counts.get(cid, 0), ext=ConnectionExtRosbag2('cdr', []), owner=self)
                self.connections.append(conn)
                self._ids[(k, cid)] = conn
            if self.recovery.torn is not None:
                self.files = self.files[:k + 1]  # a torn file is the last one that was written
                break

    def messages(self, connections=None):
        """(connection, log time ns, CDR bytes) in file order, up to the last complete message."""
        chosen = set(id(c) for c in (connections if connections is not None else self.connections))
        for k, scan in enumerate(self._scans):
            wanted = {cid for (file, cid), c in self._ids.items() if file == k and id(c) in chosen}
            for cid, log_ns, data in scan.scan(Recovery(), wanted):
                conn = self._ids.get((k, cid))
                if conn is not None:
                    yield conn, log_ns, data

    def deserialize(self, raw, msgtype: str):
        return self.typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        for scan in self._scans:
            if isinstance(scan, Sqlite3Scan):
                scan.close()
        self._scans.clear()
