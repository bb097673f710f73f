"""Reading what a cut-off or damaged rosbag2 recording holds: an MCAP without its summary or footer,
ending inside a record or with damaged chunks; a sqlite3 file truncated, with damaged pages or left
with its write-ahead log; a folder without ``metadata.yaml``. Messages come in file order; what is
damaged is skipped (an MCAP resumes at the next intact chunk, found through the summary's chunk index
or by a scan for the next chunk record; sqlite3 at the next readable row), and a `Recovery` says how
many messages there were, what was lost, the last log time and why the file ended where it did.

Longer than most modules (~480 lines): the MCAP and sqlite3 scans fill one `Recovery` record and serve
one reader (`RecoveredReader`, rosbags' reader interface), and each scan is a single class.
"""
from __future__ import annotations

import mmap
import re
import shutil
import sqlite3
import struct
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.interfaces import Connection, ConnectionExtRosbag2, MessageDefinition, MessageDefinitionFormat
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import decompress

MCAP_MAGIC = b'\x89MCAP0\r\n'
MAX_CHUNK_BYTES = 1 << 31  # a larger declared chunk is taken for a corrupt length


@dataclass
class Recovery:
    """What a scan found: complete messages, the last log time (ns), why it ended early (None: complete)
    and the damaged stretches skipped: (messages lost or None when unknown, first and last log time or None)."""

    messages: int = 0
    last_ns: int | None = None
    torn: str | None = None
    lost: list[tuple[int | None, int | None, int | None]] = field(default_factory=list)


def _chunk_records(data: bytes, compression: str, size: int, crc: int) -> bytes:
    """A chunk's records, decompressed (rosbags' codecs) and checked against size and CRC (ValueError)."""
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f'chunk declares {size} uncompressed bytes')
    try:
        return decompress(data, compression, size, crc)
    except Exception as exc:  # rosbags' ReaderError, a codec's error
        raise ValueError(str(exc).rstrip('.')) from None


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


def mcap_summary(path: Path) -> bytes | None:
    """The summary section of an MCAP file; None without an intact footer (the indexed reader refuses
    such a file itself); ValueError where it fails the CRC the footer gives."""
    size = path.stat().st_size
    with open(path, 'rb') as f:
        f.seek(max(size - 37, 0))
        tail = f.read(37)
        summary_start, _, crc = struct.unpack_from('<QQI', tail, 9) if len(tail) == 37 else (0, 0, 0)
        if tail[-8:] != MCAP_MAGIC or tail[0] != 0x02 or not 8 <= summary_start <= size - 37:
            return None
        f.seek(summary_start)
        summary = f.read(size - 37 - summary_start)
    if crc and zlib.crc32(summary + tail[:25]) != crc:
        raise ValueError('MCAP summary fails its CRC')
    return summary


def mcap_summary_damaged(path: Path) -> bool:
    """Whether the summary fails its CRC (rosbags reads the summary unchecked: a damaged chunk index or
    count there makes it skip intact chunks without a word)."""
    try:
        mcap_summary(path)
        return False
    except ValueError:
        return True


MCAP_OPCODES = range(0x01, 0x11)
RESYNC_CANDIDATE = re.compile(rb'[\x03\x04\x06].{4}\x00{4}', re.DOTALL)  # schema, channel, chunk: length < 4 GiB


class McapScan:
    """The schemas, channels and messages of an MCAP file read front to back, without relying on its
    index; a damaged chunk or record is skipped up to the next intact chunk, schema or channel record."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[int, tuple[str, str]] = {}  # id -> (type name, definition)
        self.channels: dict[int, tuple[str, int, dict]] = {}  # id -> (topic, schema id, metadata)
        self._chunk_index: list[tuple[int, dict[int, int]]] | None = None  # summary: (offset, message indexes)

    def _chunk(self, body) -> list:
        """The (opcode, body) records of a chunk record's body; ValueError when damaged."""
        fields = _Fields(body)
        start, end, usize, crc = fields.unpack('QQQI')
        compression = fields.string()
        packed = fields.take(fields.unpack('Q')[0])
        if start > end or fields.pos != len(fields.data):
            raise ValueError('inconsistent chunk header')
        records = list(_records(memoryview(_chunk_records(bytes(packed), compression, usize, crc))))
        if any(opcode not in MCAP_OPCODES for opcode, _ in records):
            raise ValueError('unknown record in chunk')
        return records

    def _summary_chunks(self) -> list[tuple[int, dict[int, int]]]:
        """Chunk offsets and their message index offsets from the summary, and the channels and schemas
        it repeats where the data section's own are damaged; [] without a readable summary."""
        if self._chunk_index is None:
            self._chunk_index = []
            try:
                for opcode, body in _records(memoryview(mcap_summary(self.path) or b'')):
                    if opcode == 0x08:
                        fields = _Fields(body)
                        _, _, offset, _ = fields.unpack('QQQQ')
                        index = _Fields(fields.take(fields.unpack('I')[0]))
                        offsets = dict(index.unpack('HQ') for _ in range(len(index.data) // 10))
                        self._chunk_index.append((offset, offsets))
                    elif opcode in (0x03, 0x04):
                        self._record(opcode, body)
            except (ValueError, struct.error, OSError):
                pass  # a damaged summary: scan for the chunks instead
        return self._chunk_index

    def _next_record(self, f, after: int, size: int) -> int | None:
        """Offset of the next intact chunk, schema or channel record after byte `after` (a recording adds
        channels between chunks): a scan for one that decodes, to its last byte (an index may be damaged
        too, and the next chunk is near)."""
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            for match in RESYNC_CANDIDATE.finditer(data, after + 1):
                pos = match.start()
                opcode, length = struct.unpack_from('<BQ', data, pos)
                if pos + 9 + length > size:
                    continue
                try:
                    body = data[pos + 9:pos + 9 + length]
                    if self._chunk(body) if opcode == 0x06 else self._record(opcode, body, keep=False) is None:
                        return pos
                except (ValueError, struct.error):
                    continue
        return None

    def _lost(self, f, pos: int, body, size: int) -> tuple[int | None, int | None, int | None]:
        """(messages, first and last log time) of a damaged chunk at `pos`, from its header and the
        summary's message indexes where they are readable; None for what is unknown."""
        first, last = struct.unpack_from('<QQ', body) if body is not None and len(body) >= 16 else (None, None)
        times: tuple[int | None, int | None] = (first, last)
        offsets = next((o for offset, o in self._summary_chunks() if offset == pos), None)
        if offsets is None:
            return None, *times
        count, logs = 0, []
        try:
            for offset in offsets.values():
                f.seek(min(offset, size))
                opcode, length = struct.unpack('<BQ', f.read(9))
                if opcode != 0x07 or offset + 9 + length > size:
                    return None, *times
                fields = _Fields(f.read(length))
                fields.unpack('H')
                pairs = _Fields(fields.take(fields.unpack('I')[0]))
                entries = [pairs.unpack('QQ')[0] for _ in range(len(pairs.data) // 16)]
                count, logs = count + len(entries), logs + entries
        except (ValueError, struct.error):
            return None, *times
        return count, min(logs, default=times[0]), max(logs, default=times[1])

    def scan(self, recovery: Recovery, wanted: set[int] | None = None):
        """Yield (channel id, log time, data) of complete messages; fills `recovery` and the channels."""
        with open(self.path, 'rb') as f:
            magic = f.read(8) == MCAP_MAGIC  # where it is damaged, the chunks decide whether this is MCAP
            yield from self._scan(f, self.path.stat().st_size, recovery, wanted)
        if not magic and not recovery.messages:
            raise ValueError(f'{self.path} is not an MCAP file (no magic, no message)')

    def _scan(self, f, size: int, recovery: Recovery, wanted: set[int] | None):
        # the record to read, and the last one read: a resync scans from there (bytes deleted inside it
        # leave the next record's start behind its end)
        pos, previous = 8, 8
        while True:
            f.seek(pos)
            head = f.read(9)
            if len(head) < 9:
                recovery.torn = f'ends inside a record header at byte {pos}' if head else 'ends without a footer'
                return
            opcode, length = struct.unpack('<BQ', head)
            if opcode in (0x02, 0x0F):  # footer / DataEnd: the data section is complete
                return
            end = pos + 9 + length
            body, damage = None, None
            if opcode not in MCAP_OPCODES:
                damage = f'unknown record 0x{opcode:02x} at byte {pos}'
            elif end > size:
                damage = f'record at byte {pos} ends {end - size} bytes past the end of the file'
            else:
                body = f.read(length)
                try:
                    messages = [m for o, b in (self._chunk(body) if opcode == 0x06 else [(opcode, body)])
                                if (m := self._record(o, b)) is not None]
                except (ValueError, struct.error) as exc:
                    what = 'chunk' if opcode == 0x06 else f'record 0x{opcode:02x}'
                    damage = f'{what} at byte {pos} is damaged ({exc})'
            if damage is not None:
                resume = self._next_record(f, min(previous, pos), size)
                if resume is not None or opcode == 0x06 and body is not None:
                    recovery.lost.append(self._lost(f, pos, body if opcode == 0x06 else None, size))
                if resume is None:
                    recovery.torn = damage
                    return
                pos = resume
                self._summary_chunks()  # its channels, where those of the data section were damaged
                continue
            for channel_id, log_ns, data in messages:
                recovery.messages += 1
                recovery.last_ns = log_ns
                if wanted is None or channel_id in wanted:
                    yield channel_id, log_ns, data
            previous, pos = pos, end

    def _record(self, opcode: int, body, keep: bool = True) -> tuple[int, int, bytes] | None:
        """A message record's (channel id, log time, data); schemas and channels are kept (`keep`);
        ValueError when the fields do not fill the record exactly."""
        fields = _Fields(body)
        if opcode == 0x03:
            schema_id, = fields.unpack('H')
            name, _encoding = fields.string(), fields.string()
            schema = (name, bytes(fields.take(fields.unpack('I')[0])).decode(errors='replace'))
            if fields.pos != len(fields.data):
                raise ValueError('schema record longer than its fields')
            if keep:
                self.schemas[schema_id] = schema
        elif opcode == 0x04:
            channel_id, schema_id = fields.unpack('HH')
            topic, _encoding = fields.string(), fields.string()
            channel = (topic, schema_id, fields.string_map())
            if fields.pos != len(fields.data):
                raise ValueError('channel record longer than its fields')
            if keep:
                self.channels[channel_id] = channel
        elif opcode == 0x05:
            channel_id, _, log_ns, _ = fields.unpack('HIQQ')
            return channel_id, log_ns, bytes(fields.data[fields.pos:])
        return None

    def topics(self) -> list[tuple[int, str, str, str, str, str]]:
        """(id, topic, type, definition, RIHS01 hash, offered QoS YAML) of every channel seen."""
        return [(cid, topic, *self.schemas.get(schema, ('', '')), meta.get('topic_type_hash', ''),
                 meta.get('offered_qos_profiles', '')) for cid, (topic, schema, meta) in sorted(self.channels.items())]


# rosbag2's messages: rowid (= id), then (id, topic_id, timestamp, data) by position (a damaged schema
# text may misspell a name)
MESSAGE_ROWS = 'SELECT rowid, * FROM messages WHERE rowid >= ? ORDER BY rowid'


class Sqlite3Scan:
    """The topics and messages (in insertion order, by row id: an index may be damaged) of a rosbag2
    sqlite3 file, read in place (immutable), or where it is truncated or has a write-ahead log, from a
    copy zero-filled to the page count in its header, with its log."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._tmp = None
        with open(path, 'rb') as f:
            head = f.read(100)
        if len(head) < 100 or not head.startswith(b'SQLite format 3\0'):
            raise ValueError(f'{path} is not an sqlite3 file')
        page = struct.unpack('>H', head[16:18])[0]
        pages = struct.unpack('>I', head[28:32])[0]
        declared = (65536 if page == 1 else page) * pages
        self.short_by = max(0, declared - path.stat().st_size)
        logs = [suffix for suffix in ('-wal', '-shm') if Path(f'{path}{suffix}').is_file()]
        if not self.short_by and not logs:
            self.db = sqlite3.connect(f'file:{path}?immutable=1', uri=True)
        else:
            self._tmp = tempfile.TemporaryDirectory(prefix='openpano-recover-')
            copy = Path(self._tmp.name) / path.name
            shutil.copyfile(path, copy)
            for suffix in logs:
                shutil.copyfile(f'{path}{suffix}', f'{copy}{suffix}')
            if self.short_by:
                with open(copy, 'r+b') as f:
                    f.truncate(declared)  # sparse zeros: the missing pages read as damaged, not absent
            self.db = sqlite3.connect(copy)
        self.db.text_factory = lambda raw: raw.decode('utf-8', errors='replace')  # damaged text is still text
        # rowid (= id), then (id, name, type, serialization_format[, offered_qos_profiles, ...]) by position
        rows = [(r[0], r[2], r[3], r[5] if len(r) > 5 else '') for r in self.db.execute('SELECT rowid, * FROM topics')]
        definitions = {}
        try:
            definitions = {t: (d, h) for t, d, h in self.db.execute(
                'SELECT topic_type, encoded_message_definition, type_description_hash FROM message_definitions')}
        except sqlite3.DatabaseError:
            pass  # older schema versions have none
        self._topics = [(i, name, msgtype, *definitions.get(msgtype, ('', '')), qos) for i, name, msgtype, qos in rows]

    def topics(self) -> list[tuple[int, str, str, str, str, str]]:
        return self._topics

    def _first_row(self, row_id: int) -> list | None:
        """[the first row at or after `row_id`] ([] past the last one), None when reading it fails."""
        try:
            return self.db.execute(f'{MESSAGE_ROWS} LIMIT 1', (row_id,)).fetchall()
        except sqlite3.DatabaseError:
            return None

    def _next_readable(self, row_id: int) -> int | None:
        """The first row id after the unreadable `row_id` from which rows read again (a search that doubles
        its step, then halves it), None when nothing after it reads."""
        failed, step = row_id, 1
        while self._first_row(row_id + step) is None:
            failed, step = row_id + step, 2 * step
            if step > 1 << 62:
                return None
        good = row_id + step
        while good - failed > 1:
            mid = (good + failed) // 2
            if self._first_row(mid) is None:
                failed = mid
            else:
                good = mid
        found = self._first_row(good)
        return found[0][0] if found else None

    def _rows(self):
        """(id, topic id, log time, data) of each row that reads, in id order; (None, n) where n unreadable
        rows were skipped, (None, None) where none reads after them."""
        row_id = 1  # rosbag2 counts from 1
        while True:
            try:
                for row in self.db.execute(MESSAGE_ROWS, (row_id,)):
                    row_id = row[0] + 1
                    yield row[0], *row[2:5]
                return
            except sqlite3.DatabaseError:
                pass
            alone = self._first_row(row_id)  # the cursor reads a row ahead: the one before the damage may read alone
            if alone == []:
                return
            if alone:
                row_id = alone[0][0] + 1
                yield alone[0][0], *alone[0][2:5]
                continue
            resume = self._next_readable(row_id)
            yield None, resume and resume - row_id
            if resume is None:
                return
            row_id = resume

    def scan(self, recovery: Recovery, wanted: set[int] | None = None):
        """Rows in id order; a stretch of unreadable rows (damaged pages) is skipped and counted."""
        gap = None  # (rows, log time before) of a skipped stretch, until the log time after it is known
        for row_id, *row in self._rows():
            if row_id is None:
                if row[0] is None:
                    recovery.torn = f'unreadable after {recovery.messages} messages'
                    return
                gap = (row[0], recovery.last_ns)
                continue
            topic_id, log_ns, data = row
            if not (isinstance(topic_id, int) and isinstance(log_ns, int) and isinstance(data, bytes)):
                gap = (gap[0] + 1 if gap else 1, gap[1] if gap else recovery.last_ns)  # a damaged row of wrong types
                continue
            if gap is not None:
                recovery.lost.append((*gap, log_ns))
                gap = None
            recovery.messages += 1
            recovery.last_ns = log_ns
            if wanted is None or topic_id in wanted:
                yield topic_id, log_ns, data
        if self.short_by:
            recovery.torn = f'file is {self.short_by} bytes shorter than its header says'

    def close(self) -> None:
        self.db.close()
        if self._tmp is not None:
            self._tmp.cleanup()


def _qos(text: str) -> list:
    """rosbags' QoS profiles of an ``offered_qos_profiles`` string ([] where it does not parse)."""
    try:
        return parse_qos(text)
    except Exception:  # rosbags' ReaderError, or YAML that is not a list of profiles
        return []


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
            for cid, topic, msgtype, msgdef, digest, qos in scan.topics():
                conn = Connection(id=len(self.connections) + 1, topic=topic, msgtype=msgtype,
                                  msgdef=MessageDefinition(MessageDefinitionFormat.MSG, msgdef), digest=digest,
                                  msgcount=counts.get(cid, 0), ext=ConnectionExtRosbag2('cdr', _qos(qos)), owner=self)
                self.connections.append(conn)
                self._ids[(k, cid)] = conn
            if self.recovery.torn is not None:
                self.files = self.files[:k + 1]  # a torn file is the last one that was written
                break

    def messages(self, connections=None):
        """(connection, log time ns, CDR bytes) in file order, up to the last complete message."""
        chosen = {id(c) for c in (connections if connections is not None else self.connections)}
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
