"""Fuzzed bags through bag_io's group reader (issue 33): MCAP and sqlite3 bags of tiny images stored in
order, shuffled, or shuffled within a few groups, then damaged (bytes flipped or overwritten, inserted,
deleted, the file cut short). Every case ends in groups or the project's ValueError, within a time
bound, and yields every group whose messages all lie in intact chunks (MCAP, CRC-checked) or rows
(sqlite3, each read back alone), and no group that was not in the bag.

CI runs FUZZ_BAG_CASES (200) cases; ``OPENPANO_FUZZ_BAG_CASES=2000`` runs more (seeded, reproducible;
``OPENPANO_FUZZ_BAG_SEED`` picks another seed)."""
import os
import random
import shutil
import sqlite3
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from support import replay_bags as rb

from openpano_ros.ros import bag_groups, bag_io, cdr
from openpano_ros.ros.bag_io import ReadCounters
from openpano_ros.ros.bag_writer import BagWriter

mcap_reader = pytest.importorskip('mcap.reader')

FUZZ_BAG_CASES = int(os.environ.get('OPENPANO_FUZZ_BAG_CASES', 200))
SEED = int(os.environ.get('OPENPANO_FUZZ_BAG_SEED', 20261223))
TOPICS = [f'/fz/cam{i}' for i in range(4)]
GROUPS = 12
PER_CHUNK = 4  # messages per MCAP chunk


def write_bag(path: Path, storage: str, records) -> list[int]:
    """The bag of `records` (topic, msgtype, log ns, raw) in list order; the chunk of each message (MCAP)."""
    writer = BagWriter(path, storage)
    topics, chunk_of = {}, []
    for k, (topic, msgtype, log_ns, raw) in enumerate(records):
        if topic not in topics:
            topics[topic] = writer.add_topic(topic, msgtype)
        writer.write(topics[topic], log_ns, raw)
        chunk_of.append(k // PER_CHUNK)
        if (k + 1) % PER_CHUNK == 0:
            writer.flush()
    writer.close()
    return chunk_of


def damage(rng: random.Random, data: bytes) -> tuple[bytes, list[tuple[int, int]], int, bool]:
    """1-3 mutations; the original byte ranges they touch, where the file was cut (its size if not), and
    whether bytes were inserted or deleted (the offsets after them shift)."""
    out, touched, cut, shifted = bytearray(data), [], len(data), False
    for _ in range(rng.randint(1, 3)):
        kind, at = rng.randrange(5), rng.randrange(8, len(data))  # (bytes before `at` keep their offsets)
        if kind == 0:
            out[at] ^= 1 << rng.randrange(8)
            touched.append((at, at + 1))
        elif kind == 1:
            run = rng.randint(1, 64)
            out[at:at + run] = rng.randbytes(min(run, len(out) - at))
            touched.append((at, at + run))
        elif kind == 2:  # insertion / deletion: everything after shifts, intact
            out[at:at] = rng.randbytes(rng.randint(1, 16))
            touched.append((at, at + 1))
            shifted = True
            break
        elif kind == 3:
            size = rng.randint(1, 64)
            del out[at:at + size]
            touched.append((at, at + size))
            shifted = True
            break
        else:
            cut = at
            del out[at:]
            break
    return bytes(out), touched, cut, shifted


def mcap_intact(path: Path, touched, cut, shifted, chunk_of) -> list[bool]:
    """Per message: whether its chunk's bytes are untouched and before the cut (offsets of the undamaged
    file), and its channel known: the schema and channel records untouched (they lie between chunks
    where a topic first comes), or the summary, which repeats them."""
    data = path.read_bytes()
    with open(path, 'rb') as f:
        spans = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length)
                 for c in mcap_reader.make_reader(f).get_summary().chunk_indexes]
    summary_start = int.from_bytes(data[-37 + 9:-37 + 17], 'little')
    definitions, pos = [], 8
    while data[pos] != 0x0F:  # up to DataEnd
        length = int.from_bytes(data[pos + 1:pos + 9], 'little')
        if data[pos] in (0x03, 0x04):
            definitions.append((pos, pos + 9 + length))
        pos += 9 + length
    channels_known = (not any(a < t1 and t0 < b for a, b in definitions for t0, t1 in touched)
                      or (cut == len(data) and not shifted and not any(t1 > summary_start for _, t1 in touched)))
    ok = [channels_known and b <= cut and not any(a < t1 and t0 < b for t0, t1 in touched) for a, b in spans]
    return [ok[c] for c in chunk_of]


def sqlite_intact(path: Path, records) -> list[bool]:
    """Per message: whether its row reads back alone, unchanged, and the topics table (its channel) reads."""
    db = sqlite3.connect(f'file:{path}?immutable=1', uri=True)
    try:
        db.execute('SELECT * FROM topics').fetchall()
    except sqlite3.DatabaseError:
        return [False] * len(records)
    out = []
    for row_id, (_, _, _, raw) in enumerate(records, 1):
        try:
            row = db.execute('SELECT data FROM messages WHERE id = ?', (row_id,)).fetchone()
            out.append(row is not None and row[0] == raw)
        except sqlite3.DatabaseError:
            out.append(False)
    db.close()
    return out


def read_groups(bag: Path) -> list[int]:
    def check(camera, shape, topic):
        if tuple(shape[:2]) != (24, 32):
            raise ValueError(f'{topic}: image is {shape[1]}x{shape[0]}, calibration resolution is 32x24')
    with bag_io.BagReader(bag, warn=lambda text: None) as reader:
        conns = bag_io.resolve_camera_connections(reader, TOPICS, bag)
        return [g.stamp_ns for g in bag_groups.iter_image_groups(reader, TOPICS, conns, check=check,
                                                              on_error=lambda err: None, counters=ReadCounters())]


def test_fuzz_bags(tmp_path):
    rng = random.Random(SEED)
    images = [np.ascontiguousarray(np.random.default_rng(i).integers(0, 256, (24, 32, 3), dtype=np.uint8))
              for i in range(4)]
    stamps = rb.stamps(GROUPS)
    messages = [(topic, rb.IMAGE, stamp, cdr.serialize_image(images[i], stamp, topic))
                for stamp in stamps for i, topic in enumerate(TOPICS)]
    counts, slowest, failures = Counter(), 0.0, []
    for case in range(FUZZ_BAG_CASES):
        storage = ('mcap', 'sqlite3')[case % 2]
        order = list(range(len(messages)))
        shuffle = rng.randrange(3)  # in order, all shuffled, shuffled within 3 groups
        if shuffle == 1:
            rng.shuffle(order)
        elif shuffle == 2:
            order.sort(key=lambda k: k + rng.uniform(0, 12))
        records = [(t, m, rb.STAMP0 + n * 1000, raw) for n, (t, m, _, raw) in enumerate(messages[k] for k in order)]
        bag = tmp_path / f'case{case}'
        chunk_of = write_bag(bag, storage, records)
        path = next(bag.glob('*.mcap' if storage == 'mcap' else '*.db3'))
        clean = path.read_bytes()
        damaged, touched, cut, shifted = damage(rng, clean) if case % 8 else (clean, [], len(clean), False)
        path.write_bytes(damaged)
        if storage == 'mcap':
            (tmp_path / 'clean.mcap').write_bytes(clean)
            intact = mcap_intact(tmp_path / 'clean.mcap', touched, cut, shifted, chunk_of)
        else:
            intact = sqlite_intact(path, records)
        lost = {stamps[order[n] // 4] for n in range(len(records)) if not intact[n]}
        expected = [s for s in stamps if s not in lost]
        start = time.monotonic()
        try:
            got = read_groups(bag)
            counts['read'] += 1
        except ValueError:
            got = []
            counts['refused'] += 1
        except Exception as exc:  # a traceback: the defect this test is for
            got = []
            failures.append((case, storage, shuffle, touched, cut, f'{type(exc).__name__}: {exc}'))
        slowest = max(slowest, time.monotonic() - start)
        missing = sorted(set(expected) - set(got))
        if missing or not set(got) <= set(stamps) or got != sorted(got):
            failures.append((case, storage, shuffle, touched, cut, len(clean), 'missing', missing, 'got', got))
        counts['groups'] += len(got)
        counts['intact groups'] += len(expected)
        counts['damaged'] += bool(touched) or cut < len(clean)
        shutil.rmtree(bag)
    print(f'fuzz bags: {FUZZ_BAG_CASES} cases, {dict(counts)}, {len(failures)} failed, slowest {slowest:.2f} s')
    assert not failures, failures[:5]
    assert counts['read'] + counts['refused'] == FUZZ_BAG_CASES and counts['damaged'] > FUZZ_BAG_CASES // 2
    assert slowest < 10.0
