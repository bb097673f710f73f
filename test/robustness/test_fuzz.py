"""Mutated inputs through the real readers (issue 18): bag message CDR bytes (the stitcher's raw parser and
bag_io's group reader), JPEG/PNG bytes, MAVLink tlog bytes and camchain YAML. Seeded; every input ends in a
result or the project's own ValueError (counted), nothing else, within a time bound."""
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import yaml
from support import nav_synthetic as syn
from support import replay_bags as rb

from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.navigation.mavlink_logs import read_tlog
from openpano_ros.paths import default_calib
from openpano_ros.ros import bag_groups, bag_io, cdr, conversions
from openpano_ros.ros.bag_io import ReadCounters

SEED = 20240518
PER_KIND = 260  # 4 kinds: > 1000 inputs


def mutate(rng: np.random.Generator, data: bytes) -> bytes:
    """One to four byte flips, overwritten runs, insertions, deletions, truncations or length-field smashes."""
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        kind = int(rng.integers(0, 6))
        at = int(rng.integers(0, max(len(out), 1)))
        if kind == 0 and out:
            out[at] ^= 1 << int(rng.integers(0, 8))
        elif kind == 1 and out:
            run = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
            out[at:at + len(run)] = run
        elif kind == 2:
            out[at:at] = rng.integers(0, 256, int(rng.integers(1, 17)), dtype=np.uint8).tobytes()
        elif kind == 3:
            del out[at:at + int(rng.integers(1, 65))]
        elif kind == 4:
            out = out[:at]
        elif out:  # a 32-bit field set to a huge or boundary value
            value = int(rng.choice([0, 1, 0x7FFFFFFF, 0xFFFFFFFF, 20000, len(out) + 1]))
            out[at:at + 4] = value.to_bytes(4, 'little' if rng.random() < 0.5 else 'big')
    return bytes(out)


def outcome(counts: Counter, call) -> None:
    """Run `call`; a result or a ValueError (the project's clear error) is counted, anything else raises."""
    try:
        call()
        counts['ok'] += 1
    except ValueError:
        counts['refused'] += 1


def test_fuzz_readers(tmp_path):
    rng = np.random.default_rng(SEED)
    start = time.monotonic()
    images = [np.ascontiguousarray(cv2.GaussianBlur(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), (5, 5), 2))
              for _ in range(4)]
    totals = {}

    # 1. serialized messages: the stitcher's raw parsers, and the bag reader over a bag of mutants
    seeds = [cdr.serialize_image(images[0], 1_700_000_000_000_000_000, 'cam0', 'bgr8'),
             cdr.serialize_compressed(images[1], 1_700_000_000_000_000_000, 'cam1')]
    counts = Counter()
    for k in range(PER_KIND):
        raw = mutate(rng, seeds[k % 2])
        if k % 2 == 0:
            outcome(counts, lambda raw=raw: conversions.msg_to_image(cdr.parse_image(raw)))
        else:
            outcome(counts, lambda raw=raw: conversions.decode_compressed(
                (fields := cdr.parse_compressed(raw)).format, fields.data, max_size=(32, 24)))
    assert counts['refused'] > PER_KIND // 4 and counts['ok'] > 0
    totals['cdr'] = counts
    topics = [f'/c{i}' for i in range(4)]
    stamps = rb.stamps(PER_KIND // 4)
    records = []
    for k, stamp in enumerate(stamps):  # every other group has one mutated message
        for i, topic in enumerate(topics):
            msgtype = rb.IMAGE if i < 2 else rb.COMPRESSED
            raw = (cdr.serialize_image(images[i], stamp, topic) if i < 2
                   else cdr.serialize_compressed(images[i], stamp, topic))
            records.append((topic, msgtype, stamp + i, mutate(rng, raw) if k % 2 and i == k // 2 % 4 else raw))
    bag = rb.write_records(tmp_path / 'fuzz_bag', records)
    read = ReadCounters()
    errors = []
    shapes = set()
    with bag_io.open_bag(bag) as reader:
        conns = bag_io.resolve_camera_connections(reader, topics, bag)

        def check(camera, shape, topic):
            if tuple(shape[:2]) != (24, 32):
                raise ValueError(f'{topic}: image is {shape[1]}x{shape[0]}, calibration resolution is 32x24')
        for group in bag_groups.iter_image_groups(reader, topics, conns, on_error=errors.append, check=check,
                                              counters=read):
            shapes.update(im.shape for im in group.images)
    assert read.messages == len(records) and read.errors == len(errors) > 0
    assert shapes == {(24, 32, 3)} and len(stamps) // 2 <= read.groups < len(stamps)
    assert all(str(e).startswith(('/c0 at', '/c1 at', '/c2 at', '/c3 at')) for e in errors)

    # 2. JPEG / PNG bytes
    counts = Counter()
    encoded = [conversions.encode_jpeg(images[2], 90), cv2.imencode('.png', images[3])[1].tobytes()]
    for k in range(PER_KIND):
        data = mutate(rng, encoded[k % 2])
        outcome(counts, lambda k=k, data=data: conversions.decode_compressed('png' if k % 2 else 'jpeg', data,
                                                                          max_size=(32, 24)))
    assert counts['refused'] > 0 and counts['ok'] > 0
    totals['image'] = counts

    # 3. MAVLink telemetry logs: the tlog reader counts what it could not use, never raises
    flight = syn.Flight(duration=2.0, garbage=False)
    tlog = flight.tlog_bytes()
    counts = Counter()
    path = tmp_path / 'fuzz.tlog'
    for _ in range(PER_KIND):
        path.write_bytes(mutate(rng, tlog))
        try:
            records_read = read_tlog(str(path))
            stats = records_read.stats
            counts['ok'] += 1
            counts['damaged'] += (stats.garbage_bytes + stats.crc_errors + stats.truncated + stats.unknown) > 0
        except ValueError:
            counts['refused'] += 1
    assert counts['ok'] + counts['refused'] == PER_KIND and counts['damaged'] > PER_KIND // 2
    totals['mavlink'] = counts

    # 4. camchain YAML: text mutations and structural ones (values swapped for hostile ones)
    text = Path(default_calib()).read_text()
    chain = yaml.safe_load(text)
    hostile = [float('nan'), float('inf'), -1.0, 0, 1e30, True, 'wide', None, [], {}, [1, 2], '&a [*a]']
    counts = Counter()
    path = tmp_path / 'fuzz_chain.yaml'
    for k in range(PER_KIND):
        if k % 2:
            path.write_bytes(mutate(rng, text.encode()))
        else:
            doc = yaml.safe_load(text)
            cam = f'cam{int(rng.integers(0, len(chain)))}'
            key = str(rng.choice(sorted(doc[cam])))
            doc[cam][key] = hostile[int(rng.integers(0, len(hostile)))]
            path.write_text(yaml.safe_dump(doc))
        outcome(counts, lambda: load_camchain(path, log_warnings=False))
    assert counts['refused'] > PER_KIND // 4 and counts['ok'] > 0
    totals['camchain'] = counts

    assert sum(sum(c.values()) - c['damaged'] for c in totals.values()) >= 1000
    assert time.monotonic() - start < 180, totals  # ~11 s on a quiet machine: a hang, not a slow one
