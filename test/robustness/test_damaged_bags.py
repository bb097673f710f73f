"""Bags as merging, damage and interrupted writers leave them (issue 33, defects 8-11 and 13): a damaged
MCAP chunk or sqlite3 page costs only its messages, storage order does not matter, a stamp jump of the
whole rig is a new epoch and a lone implausible group costs only itself, a folder of storage files
without metadata.yaml is one bag, and the replay's output bag survives SIGKILL and a full disk."""
import json
import os
import random
import resource
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from support import replay_bags as rb

from openpano_ros.cli.main import main
from openpano_ros.ros import bag_groups, bag_io
from openpano_ros.ros.bag_io import ReadCounters
from openpano_ros.ros.bag_writer import BagWriter

mcap_reader = pytest.importorskip('mcap.reader')
stream_reader = pytest.importorskip('mcap.stream_reader')

TS = get_typestore(Stores.ROS2_JAZZY)
TOPICS = [f'/pano/cam{i}/image_raw' for i in range(4)]
SMALL = ['--erp-size', '160', '80', '--no-progress', '--method', 'fixed_feather']
REPO = Path(__file__).resolve().parents[2]
JUMP_NS = 1000 * 10**9


def storage_file(bag: Path) -> Path:
    return next(p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))


def read_groups(bag: Path) -> tuple[list[int], ReadCounters, list[str]]:
    """Group stamps bag_io yields, its counters and its warnings."""
    counters, warnings = ReadCounters(), []
    with bag_io.BagReader(bag, warn=warnings.append) as reader:
        conns = bag_io.resolve_camera_connections(reader, TOPICS, bag)
        stamps = [g.stamp_ns for g in bag_groups.iter_image_groups(reader, TOPICS, conns, counters=counters)]
    return stamps, counters, warnings


def replay(rig, bag: Path, out: Path, *extra: str) -> tuple[int, dict | None]:
    stats = out.parent / f'{out.name}.stats.json'
    rc = main(['replay', str(bag), '--calib', str(rig['chain']), '--out', str(out), '--stats', str(stats),
               *SMALL, *extra])
    return rc, json.loads(stats.read_text()) if stats.exists() else None


def erp_stamps(bag: Path, reader_class=AnyReader) -> list[int]:
    """Header stamps of /pano/erp, read by rosbags (any reader opens the bag), or bag_io's BagReader."""
    with (AnyReader([bag], default_typestore=TS) if reader_class is AnyReader
          else bag_io.BagReader(bag, warn=lambda text: None)) as reader:
        conns = [c for c in reader.connections if c.topic.lstrip('/') == 'pano/erp']  # (erp_topic may be relative)
        return [bag_io.stamp_ns(reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages(conns)]


def restamped(records, order_seed: int | None = None):
    """The records logged in their list order (shuffled first with `order_seed`), 1 us apart."""
    records = list(records)
    if order_seed is not None:
        random.Random(order_seed).shuffle(records)
    return [(t, m, rb.STAMP0 + k * 1000, raw) for k, (t, m, _, raw) in enumerate(records)]


def group_of(topic: str, log_ns: int) -> int:
    return log_ns - 1000 * TOPICS.index(topic)  # camera i is logged i microseconds after the stamp


# ---------------------------------------------------------------- defect 8: one damaged chunk or page

def write_openpano_bag(path: Path, records) -> Path:
    writer = BagWriter(path, 'mcap')
    topics = {}
    for topic, msgtype, log_ns, raw in records:
        topics.setdefault(topic, topics.get(topic) or writer.add_topic(topic, msgtype))
        writer.write(topics[topic], log_ns, raw)
    writer.close()
    return path


@pytest.mark.parametrize('writer', ['rosbags', 'openpano'])
def test_a_damaged_mcap_chunk_costs_only_its_groups(bag_rig, tmp_path, writer):
    """Garbage over the records of the middle chunk (rosbags writes no chunk CRC, openpano does): the
    groups of every intact chunk are read, the lost messages counted with their log times."""
    stamps = rb.stamps(40)
    records = rb.camera_records(TOPICS, stamps, bag_rig['images'])
    bag = (rb.write_records(tmp_path / 'in', records) if writer == 'rosbags'
           else write_openpano_bag(tmp_path / 'in', records))
    path = storage_file(bag)
    with open(path, 'rb') as f:
        chunk_offsets = [c.chunk_start_offset for c in mcap_reader.make_reader(f).get_summary().chunk_indexes]
        f.seek(0)
        chunks = [c for c in stream_reader.StreamReader(f, emit_chunks=True).records if type(c).__name__ == 'Chunk']
    assert len(chunks) == len(chunk_offsets) >= 10
    middle = len(chunks) // 2
    lost = [m.log_time for m in stream_reader.breakup_chunk(chunks[middle]) if type(m).__name__ == 'Message']
    data = bytearray(path.read_bytes())
    records_at = chunk_offsets[middle] + 9 + 28 + 4 + len(chunks[middle].compression) + 8
    data[records_at:records_at + 64] = random.Random(8).randbytes(64)  # the first record's header and more
    path.write_bytes(bytes(data))
    lost_groups = {group_of(t, log_ns) for t, _, log_ns, _ in records if log_ns in lost}
    expected = [s for s in stamps if s not in lost_groups]
    assert 0 < len(lost_groups) < 5

    got, counters, warnings = read_groups(bag)
    assert got == expected
    assert counters.lost == len(lost) and counters.lost_span_ns == [min(lost), max(lost)]
    assert len(warnings) == 1 and f'{len(lost)} messages lost (logged from {bag_io.format_stamp(min(lost))} to ' \
                                  f'{bag_io.format_stamp(max(lost))}) in 1 damaged stretch' in warnings[0]
    rc, stats = replay(bag_rig, bag, tmp_path / 'out')
    assert rc == 0 and erp_stamps(tmp_path / 'out') == expected
    assert stats['groups']['lost'] == len(lost) and stats['groups']['lost_span_ns'] == [min(lost), max(lost)]


def test_a_damaged_sqlite3_page_costs_only_its_rows(bag_rig, tmp_path):
    """A zeroed table page in the middle of the file: the rows that read back intact are all read."""
    stamps = rb.stamps(40)
    records = rb.camera_records(TOPICS, stamps, bag_rig['images'])
    bag = rb.write_records(tmp_path / 'in', records, 'sqlite3')
    path = storage_file(bag)
    data = bytearray(path.read_bytes())
    page = int.from_bytes(data[16:18], 'big')
    leaves = [k for k in range(1, len(data) // page) if data[k * page] == 0x0D]  # table b-tree leaf pages
    assert len(leaves) >= 40
    damaged = leaves[len(leaves) // 2]
    data[damaged * page:(damaged + 1) * page] = bytes(page)
    path.write_bytes(bytes(data))
    db = sqlite3.connect(f'file:{path}?immutable=1', uri=True)
    unreadable = []
    for row_id, (topic, _, log_ns, raw) in enumerate(records, 1):  # ground truth: each row on its own
        try:
            assert db.execute('SELECT data FROM messages WHERE id = ?', (row_id,)).fetchone()[0] == raw
        except sqlite3.DatabaseError:
            unreadable.append((topic, log_ns))
    db.close()
    assert 0 < len(unreadable) < 8
    lost_groups = {group_of(t, log_ns) for t, log_ns in unreadable}
    got, counters, warnings = read_groups(bag)
    assert got == [s for s in stamps if s not in lost_groups]
    assert counters.lost == len(unreadable) and len(warnings) == 1
    assert f'{len(unreadable)} messages lost' in warnings[0]


# ---------------------------------------------------------------- defect 9: storage order

@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_storage_order_does_not_matter(bag_rig, tmp_path, storage):
    """Valid messages stored (and logged) in a shuffled order: every group, in stamp order."""
    stamps = rb.stamps(40)
    bag = rb.write_records(tmp_path / 'in', restamped(rb.camera_records(TOPICS, stamps, bag_rig['images']), 9), storage)
    got, counters, _ = read_groups(bag)
    assert got == stamps and counters.late == counters.incomplete == 0 and counters.reorder_depth > 100
    rc, stats = replay(bag_rig, bag, tmp_path / 'out')
    assert rc == 0 and erp_stamps(tmp_path / 'out') == stamps and stats['groups']['written'] == 40


# ---------------------------------------------------------------- defect 10: jumps and outliers

def test_a_jump_of_the_whole_rig_is_a_new_epoch(bag_rig, tmp_path):
    stamps = rb.stamps(40)
    jumped = stamps[:20] + [s + JUMP_NS for s in stamps[20:]]
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, jumped, bag_rig['images']))
    got, counters, _ = read_groups(bag)
    assert got == jumped and counters.jumps == 1 and counters.implausible == 0
    rc, stats = replay(bag_rig, bag, tmp_path / 'out')
    assert rc == 0 and erp_stamps(tmp_path / 'out') == jumped and stats['groups']['jumps'] == 1


def test_one_implausible_group_costs_only_itself(bag_rig, tmp_path):
    stamps = rb.stamps(40)
    odd = stamps[:20] + [stamps[20] + JUMP_NS] + stamps[21:]
    bag = rb.write_records(tmp_path / 'in', restamped(rb.camera_records(TOPICS, odd, bag_rig['images'])))
    got, counters, _ = read_groups(bag)
    assert got == stamps[:20] + stamps[21:] and counters.implausible == 4 and counters.jumps == 0


# ---------------------------------------------------------------- defect 11: no metadata.yaml

@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_folder_of_storage_files_without_metadata_is_one_bag(bag_rig, tmp_path, capfd, storage):
    stamps = rb.stamps(6)
    bag = rb.write_records(tmp_path / 'copied', rb.camera_records(TOPICS, stamps, bag_rig['images']), storage)
    (bag / 'metadata.yaml').unlink()
    path = storage_file(bag)
    path.rename(bag / f'renamed{path.suffix}')  # not named after its folder
    assert bag_io.is_bag(bag)
    out = tmp_path / 'out'
    rc, stats = replay(bag_rig, bag, out)
    assert rc == 0 and (out / 'metadata.yaml').is_file() and erp_stamps(out) == stamps
    assert stats['groups']['written'] == 6
    err = capfd.readouterr().err
    assert err.count('warning:') == (0 if storage == 'mcap' else 1), err  # MCAP: read through its own index


# ---------------------------------------------------------------- defect 13: outputs that survive

def replay_process(rig, bag: Path, out: Path, png: Path, *extra: str, limit_bytes: int | None = None):
    """A replay in its own process; with `limit_bytes`, under that file size limit (`ulimit -f`; state
    jobs in threads then, as job processes pass their data through files)."""
    env = {**os.environ, 'PYTHONPATH': str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', '')}
    if limit_bytes is not None:
        config = out.parent / 'threads.yaml'
        config.write_text('stitcher:\n  ros__parameters:\n    job_runner: thread\n')
        extra = (*extra, '--config', str(config))

    def limit() -> None:
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return subprocess.Popen([sys.executable, '-m', 'openpano_ros.cli.main', 'replay', str(bag), '--calib',
                             str(rig['chain']), '--out', str(out), '--png-dir', str(png), *SMALL, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=bag.parent,
                            start_new_session=True, preexec_fn=limit)


def png_stamps(png: Path) -> list[int]:
    return sorted(int(p.stem) for p in png.glob('*.png'))


def test_sigkill_loses_no_erp_written_and_reindex_completes_the_bag(bag_rig, tmp_path, capfd):
    stamps = rb.stamps(80)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    out, png = tmp_path / 'out', tmp_path / 'png'
    proc = replay_process(bag_rig, bag, out, png, '--rate', '5')
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None and len(png_stamps(png)) < 12:
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    shown = png_stamps(png)  # every ERP of these reached the bag before its PNG was written
    assert (out / 'metadata.yaml').is_file()
    recovered = erp_stamps(out, bag_io.BagReader)
    assert len(recovered) >= len(shown) >= 12 and recovered[:len(shown)] == shown == stamps[:len(shown)]
    assert main(['reindex', str(out)]) == 0
    assert f'reindex {out}: {len(recovered)} messages on 1 topics' in capfd.readouterr().out
    assert erp_stamps(out) == recovered  # every reader now
    info = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['message_count'] == len(recovered)
    assert sorted(f.name for f in out.iterdir()) == ['metadata.yaml', f'{out.name}.mcap']


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_full_disk_leaves_a_complete_bag_of_what_was_written(bag_rig, tmp_path, storage):
    """`ulimit -f` (EFBIG) mid-replay: one error line, exit 2, and a bag holding every ERP whose PNG was
    written: an MCAP every reader opens (cut back to its last complete chunk, then summary and footer), a
    sqlite3 file with what its write-ahead log committed."""
    stamps = rb.stamps(30)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    out, png = tmp_path / 'out', tmp_path / 'png'
    proc = replay_process(bag_rig, bag, out, png, '--storage', storage, limit_bytes=600_000)  # ~ 15 ERPs of 38 KB
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err
    lines = [line for line in err.splitlines() if 'error' in line]
    assert len(lines) == 1 and f'writing {out}' in lines[0] and 'Traceback' not in err, err
    written = png_stamps(png)
    assert 5 <= len(written) < 30
    assert erp_stamps(out, AnyReader if storage == 'mcap' else bag_io.BagReader) == written == stamps[:len(written)]
    info = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['message_count'] == len(written)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_reindex_completes_a_killed_recording(bag_rig, tmp_path, capfd, storage):
    """A writer killed mid-recording (no close): `openpano reindex` rewrites it complete, with its
    topics' QoS and type hashes, and every reader gets what bag_io's torn-bag reader got."""
    stamps = rb.stamps(20)
    records = rb.camera_records(TOPICS, stamps, bag_rig['images'], kind='jpeg')
    (tmp_path / 'records.json').write_text(json.dumps([(t, m, s, raw.hex()) for t, m, s, raw in records]))
    rec = tmp_path / 'rec'
    code = ('import json, os, signal\n'
            'from openpano_ros.ros.bag_writer import BagWriter, QosProfile\n'
            f'w = BagWriter({str(rec)!r}, {storage!r})\n'
            'topics = {}\n'
            f'for t, m, s, raw in json.load(open({str(tmp_path / "records.json")!r})):\n'
            '    topic = topics.get(t) or topics.setdefault(t, w.add_topic(t, m, QosProfile("best_effort", depth=3)))\n'
            '    w.write(topic, s, bytes.fromhex(raw))\n'
            'os.kill(os.getpid(), signal.SIGKILL)\n')
    env = {**os.environ, 'PYTHONPATH': str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', '')}
    assert subprocess.run([sys.executable, '-c', code], env=env).returncode == -signal.SIGKILL
    with bag_io.BagReader(rec, warn=lambda text: None) as reader:
        torn = [(c.topic, log_ns, bytes(raw)) for c, log_ns, raw in reader.messages()]
    assert 0 < len(torn) <= len(records)
    copy = shutil.copytree(rec, tmp_path / 'copy')
    assert main(['reindex', str(copy)]) == 0
    with AnyReader([copy], default_typestore=TS) as reader:
        assert [(c.topic, log_ns, bytes(raw)) for c, log_ns, raw in reader.messages()] == torn
        conn = next(c for c in reader.connections if c.topic == TOPICS[0])
        assert conn.digest == TS.hash_rihs01(rb.COMPRESSED)
        assert (conn.ext.offered_qos_profiles[0].depth, conn.ext.offered_qos_profiles[0].reliability.name) == (
            3, 'BEST_EFFORT')
    assert sorted(p.suffix for p in copy.iterdir()) == sorted(['.yaml', storage_file(rec).suffix])
    assert main(['reindex', str(tmp_path / 'records.json')]) == 2
    assert 'not a rosbag2 folder' in capfd.readouterr().err
