"""Bags as rosbag2 writes them (issue 17 item 7) and bags as the field leaves them (issue 18: double
Ctrl-C, corrupt messages, torn and unclosed recordings, decompression bombs)."""
import json
import os
import resource
import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from support import nav_synthetic as syn
from support import replay_bags as rb

from openpano_ros.cli.main import main
from openpano_ros.cli.replay.single import StopSignals
from openpano_ros.ros import bag_io
from openpano_ros.ros.bag_io import format_stamp

mcap_reader = pytest.importorskip('mcap.reader')  # the mcap package: the second reader of every MCAP here
StreamReader = pytest.importorskip('mcap.stream_reader').StreamReader

TS = get_typestore(Stores.ROS2_JAZZY)
TOPICS = [f'/pano/cam{i}/image_raw' for i in range(4)]
SMALL = ['--erp-size', '320', '160', '--no-progress']
REPO = Path(__file__).resolve().parents[2]
IMAGE_HASH = 'RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47'  # rclpy on Jazzy


def storage_file(bag: Path) -> Path:
    return next(p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))


def rosbags_stamps(bag: Path) -> dict[str, list[int]]:
    """topic -> header stamps, read by rosbags."""
    out: dict[str, list[int]] = {}
    with AnyReader([bag], default_typestore=TS) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(rb_stamp(reader.deserialize(raw, conn.msgtype)))
    return out


def rb_stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def mcap_stamps(path: Path) -> dict[str, list[int]]:
    """topic -> log times, read by the mcap package through the summary, CRCs checked."""
    out: dict[str, list[int]] = {}
    with open(path, 'rb') as f:
        reader = mcap_reader.make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        for _, channel, message in reader.iter_messages():
            out.setdefault(channel.topic, []).append(message.log_time)
    return out


def replay(rig, bag: Path, out: Path, *extra: str) -> int:
    return main(['replay', str(bag), '--calib', str(rig['chain']), '--out', str(out), '--method', 'fixed_feather',
                 *SMALL, *extra])


# ---------------------------------------------------------------- rosbag2 as Jazzy writes it

def test_mcap_output_has_rosbag2_channel_metadata(bag_rig, tmp_path):
    stamps = rb.stamps(4)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images'], kind='jpeg'))
    out = tmp_path / 'out'
    assert replay(bag_rig, bag, out, '--compressed', '--sectors', '2') == 0
    expected = {'/pano/erp': 'sensor_msgs/msg/Image', '/pano/erp/compressed': 'sensor_msgs/msg/CompressedImage',
                '/pano/sector0/image_raw': 'sensor_msgs/msg/Image', '/pano/sector1/image_raw': 'sensor_msgs/msg/Image',
                '/pano/sector0/camera_info': 'sensor_msgs/msg/CameraInfo',
                '/pano/sector1/camera_info': 'sensor_msgs/msg/CameraInfo'}
    with open(storage_file(out), 'rb') as f:
        reader = mcap_reader.make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(expected)
        for topic, channel in channels.items():
            schema = summary.schemas[channel.schema_id]
            assert (schema.name, schema.encoding, channel.message_encoding) == (expected[topic], 'ros2msg', 'cdr')
            assert channel.metadata['topic_type_hash'] == TS.hash_rihs01(expected[topic])
            (qos,) = yaml.safe_load(channel.metadata['offered_qos_profiles'])
            assert (qos['reliability'], qos['durability'], qos['history']) == ('reliable', 'volatile', 'keep_last')
            assert qos['depth'] == 2 and qos['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
            assert summary.statistics.channel_message_counts[channel.id] == 4
        assert channels['/pano/erp'].metadata['topic_type_hash'] == IMAGE_HASH
        (record,) = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
        assert record.metadata['ROS_DISTRO'] == 'jazzy'
        embedded = yaml.safe_load(record.metadata['serialized_metadata'])['rosbag2_bagfile_information']
        assert embedded['ros_distro'] == 'jazzy' and embedded['message_count'] == 24
    info = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert (info['version'], info['storage_identifier'], info['ros_distro']) == (9, 'mcap', 'jazzy')
    erp_meta = next(t['topic_metadata'] for t in info['topics_with_message_count']
                    if t['topic_metadata']['name'] == '/pano/erp')
    assert erp_meta['type_description_hash'] == IMAGE_HASH and erp_meta['offered_qos_profiles'][0]['depth'] == 2
    with AnyReader([out], default_typestore=TS) as reader:  # rosbags sees the same
        conn = next(c for c in reader.connections if c.topic == '/pano/erp')
        assert conn.digest == IMAGE_HASH and conn.ext.offered_qos_profiles[0].depth == 2
    assert rosbags_stamps(out)['/pano/sector1/camera_info'] == stamps
    assert mcap_stamps(storage_file(out))['/pano/erp'] == stamps


def test_sqlite3_output_has_the_jazzy_schema(bag_rig, tmp_path):
    stamps = rb.stamps(3)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images'], kind='jpeg'))
    out = tmp_path / 'out'
    assert replay(bag_rig, bag, out, '--storage', 'sqlite3') == 0
    db = sqlite3.connect(storage_file(out))
    assert db.execute('SELECT schema_version, ros_distro FROM schema').fetchall() == [(4, 'jazzy')]
    ((name, msgtype, fmt, qos, digest),) = db.execute(
        'SELECT name, type, serialization_format, offered_qos_profiles, type_description_hash FROM topics')
    assert (name, msgtype, fmt, digest) == ('/pano/erp', 'sensor_msgs/msg/Image', 'cdr', IMAGE_HASH)
    assert yaml.safe_load(qos)[0]['depth'] == 2
    assert db.execute('SELECT topic_type, encoding FROM message_definitions').fetchall() == [
        ('sensor_msgs/msg/Image', 'ros2msg')]
    (version, text), = db.execute('SELECT metadata_version, metadata FROM metadata')
    assert version == 9 and yaml.safe_load(text)['rosbag2_bagfile_information']['ros_distro'] == 'jazzy'
    assert not list(out.glob('*-wal'))  # checkpointed: one self-contained file
    assert rosbags_stamps(out)['/pano/erp'] == stamps


# ---------------------------------------------------------------- signals

@pytest.mark.parametrize('storage, signum, whole_group', [('mcap', signal.SIGINT, True),
                                                         ('sqlite3', signal.SIGTERM, False)])
def test_second_signal_does_not_tear_the_bag(bag_rig, tmp_path, storage, signum, whole_group):
    """Two signals 50 ms apart after the first ERPs (with SIGINT to the whole process group, as a
    terminal's Ctrl-C): exit 130, a bag both readers open, and the stats file."""
    stamps = rb.stamps(80)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    out, png, stats = tmp_path / 'out', tmp_path / 'png', tmp_path / 'stats.json'
    env = {**os.environ, 'PYTHONPATH': str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', '')}
    proc = subprocess.Popen([sys.executable, '-m', 'openpano_ros.cli.main', 'replay', str(bag), '--calib',
                             str(bag_rig['chain']), '--out', str(out), '--rate', '5', '--method', 'fixed_feather',
                             '--storage', storage, '--png-dir', str(png), '--stats', str(stats), *SMALL],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and len(list(png.glob('*.png'))) < 2:
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        for _ in range(2):
            os.killpg(proc.pid, signum) if whole_group else proc.send_signal(signum)
            time.sleep(0.05)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert 'cli/replay' not in err and 'bag_writer' not in err  # (the second may come after the closing)
    if not whole_group:  # (the group's SIGINT also reaches the job process, whose traceback is its own)
        assert 'Traceback' not in err
    written = rosbags_stamps(out)['/pano/erp']
    assert 2 <= len(written) < 80 and written == stamps[:len(written)]
    if storage == 'mcap':
        assert mcap_stamps(storage_file(out))['/pano/erp'] == written
    assert json.loads(stats.read_text())['groups']['written'] == len(written)


def test_later_signals_are_answered_not_raised(capfd):
    """In-process, without the race of the test above: the first signal sets the stop, later ones
    are counted and answered with one line each, and restore() puts the previous handlers back."""
    previous = signal.getsignal(signal.SIGTERM)
    stop = StopSignals()
    stop.install()
    try:
        for _ in range(3):
            os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 10
        while stop.repeated < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.restore()
    assert stop.event.is_set() and stop.signal == signal.SIGTERM and stop.repeated == 2
    assert capfd.readouterr().err.count('closing the outputs first') == 2
    assert signal.getsignal(signal.SIGTERM) is previous


# ---------------------------------------------------------------- torn, unclosed and corrupt bags

def mcap_complete_messages(path: Path) -> int:
    """Ground truth for a torn MCAP: the messages the mcap package's stream reader gets before the torn record."""
    count = 0
    try:
        with open(path, 'rb') as f:
            for record in StreamReader(f, skip_magic=False).records:
                count += type(record).__name__ == 'Message'
    except Exception:  # the torn record
        pass
    return count


def torn_copy(bag: Path, root: Path, fraction: float) -> Path:
    cut = root / f'{bag.name}_{round(fraction * 100)}'
    shutil.copytree(bag, cut)
    data = storage_file(cut).read_bytes()
    storage_file(cut).write_bytes(data[:int(len(data) * fraction)])
    return cut


def groups_in(records, n: int) -> list[int]:
    seen: dict[int, int] = {}
    for topic, _, log_ns, _ in records[:n]:
        stamp = log_ns - 1000 * TOPICS.index(topic)  # camera i logged i microseconds after the stamp
        seen[stamp] = seen.get(stamp, 0) + 1
    return sorted(s for s, k in seen.items() if k == 4)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
@pytest.mark.parametrize('fraction', [0.5, 0.95])
def test_truncated_bag_is_read_up_to_the_last_complete_message(bag_rig, tmp_path, capfd, storage, fraction):
    flight = syn.Flight()
    flight.write_tlog(str(tmp_path / 'flight.tlog'))
    stamps = flight.group_stamps_ns(rate=10.0)[:40]
    records = sorted(rb.camera_records(TOPICS, stamps, bag_rig['images'], kind='jpeg'), key=lambda r: r[2])
    bag = rb.write_records(tmp_path / 'in', records, storage)
    cut = torn_copy(bag, tmp_path, fraction)
    warnings = []
    with bag_io.BagReader(cut, warn=warnings.append) as reader:
        got = [(c.topic, log_ns, bytes(raw)) for c, log_ns, raw in reader.messages()]
    n = len(got)
    if storage == 'mcap':
        assert n == mcap_complete_messages(storage_file(cut)) > 0
    else:
        assert n >= (0.4 if fraction == 0.5 else 0.85) * len(records)
    assert got == [(t, log_ns, raw) for t, _, log_ns, raw in records[:n]]  # exactly the front of the bag
    expected = groups_in(records, n)
    assert 0 < len(expected) < 40
    warning = f'recovered {n} complete messages, the last logged at {format_stamp(records[n - 1][2])}'
    assert len(warnings) == 1 and warnings[0].endswith(warning) and str(cut) in warnings[0]

    assert replay(bag_rig, cut, tmp_path / 'out', '--stats', str(tmp_path / 'stats.json')) == 0
    err = capfd.readouterr().err
    assert err.count(warning) == 1 and err.count('warning:') == 1, err
    assert rosbags_stamps(tmp_path / 'out')['/pano/erp'] == expected

    again = shutil.copytree(cut, tmp_path / 'again')  # a bag warns once per process
    assert main(['associate', '--bag', str(again), '--mavlink', str(tmp_path / 'flight.tlog'),
                 '--out', str(tmp_path / 'nav.csv')]) == 0
    err = capfd.readouterr().err
    assert err.count(warning) == 1, err
    rows = (tmp_path / 'nav.csv').read_text().splitlines()[1:]
    assert [int(r.split(',')[0]) for r in rows] == expected


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_killed_writer_leaves_a_readable_recording(bag_rig, tmp_path, capfd, storage):
    """A recorder that dies (SIGKILL: no close) leaves what it had flushed, and the metadata.yaml written
    at its start (issue 33 defect 13)."""
    stamps = rb.stamps(30)
    records = sorted(rb.camera_records(TOPICS, stamps, bag_rig['images'], kind='jpeg'), key=lambda r: r[2])
    (tmp_path / 'records.json').write_text(json.dumps([(t, m, s, raw.hex()) for t, m, s, raw in records]))
    bag = tmp_path / 'rec'
    code = ('import json, os, signal, sys\n'
            'from openpano_ros.ros.bag_writer import BagWriter\n'
            f'w = BagWriter({str(bag)!r}, {storage!r})\n'
            f'records = json.load(open({str(tmp_path / "records.json")!r}))\n'
            'topics = {}\n'
            'for t, m, s, raw in records:\n'
            '    topic = topics.get(t) or topics.setdefault(t, w.add_topic(t, m))\n'
            '    w.write(topic, s, bytes.fromhex(raw))\n'
            'os.kill(os.getpid(), signal.SIGKILL)\n')
    env = {**os.environ, 'PYTHONPATH': str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', '')}
    assert subprocess.run([sys.executable, '-c', code], env=env).returncode == -signal.SIGKILL
    assert (bag / 'metadata.yaml').exists() and bag_io.is_bag(bag)
    warnings = []
    with bag_io.BagReader(bag, warn=warnings.append) as reader:
        got = [(c.topic, log_ns, bytes(raw)) for c, log_ns, raw in reader.messages()]
    n = len(got)
    if storage == 'mcap':  # the chunks written before the kill; the one in memory is lost
        assert n == mcap_complete_messages(storage_file(bag)) and 0 < n < len(records)
    else:  # every message committed to the write-ahead log
        assert n == len(records)
    assert got == [(t, log_ns, raw) for t, _, log_ns, raw in records[:n]]
    assert len(warnings) == 1 and f'recovered {n} complete messages' in warnings[0]
    assert ('File end magic is invalid' if storage == 'mcap' else 'the recording was not closed') in warnings[0]
    assert replay(bag_rig, bag, tmp_path / 'out') == 0
    assert capfd.readouterr().err.count(f'recovered {n} complete messages') == 1
    assert rosbags_stamps(tmp_path / 'out')['/pano/erp'] == groups_in(records, n)


def test_associate_skips_a_corrupt_message_with_its_topic_and_stamp(tmp_path, capsys):
    flight = syn.Flight()
    flight.write_tlog(str(tmp_path / 'flight.tlog'))
    stamps = flight.group_stamps_ns(rate=10.0)[:12]
    tiny = [[np.random.default_rng(i).integers(0, 255, (8, 8, 3), dtype=np.uint8) for i in range(4)]]
    good = rb.camera_records(TOPICS, stamps, tiny)
    raw = next(r[3] for r in good if r[0] == TOPICS[1] and r[2] == stamps[4] + 1000)
    bag = rb.write_records(tmp_path / 'bag', rb.camera_records(TOPICS, stamps, tiny, replace={(4, 1): raw[:30]}))
    groups = bag_io.read_group_stamps(bag, TOPICS)
    assert groups.corrupt == 1 and groups.stamps_ns == [s for k, s in enumerate(stamps) if k != 4]
    err = capsys.readouterr().err
    assert f'{TOPICS[1]} at stamp {format_stamp(stamps[4])}: corrupt sensor_msgs/msg/Image message (30 bytes)' in err
    assert main(['associate', '--bag', str(bag), '--mavlink', str(tmp_path / 'flight.tlog'),
                 '--out', str(tmp_path / 'nav.csv')]) == 0
    out, err = capsys.readouterr()
    assert err.count(f'{TOPICS[1]} at stamp {format_stamp(stamps[4])}') == 1 and 'Traceback' not in err
    assert '11 groups from 4 camera topics (1 incomplete, 1 corrupt messages skipped)' in out
    assert len((tmp_path / 'nav.csv').read_text().splitlines()) == 1 + 11


# ---------------------------------------------------------------- decoding

def png_bomb(side: int) -> bytes:
    """A real grey PNG of side x side zero pixels (about 400 KB at 20000), compressed row by row."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack('>I', len(body)) + kind + body + struct.pack('>I', zlib.crc32(kind + body))
    packer, row, parts = zlib.compressobj(9), bytes(side + 1), []
    for _ in range(side):
        parts.append(packer.compress(row))
    parts.append(packer.flush())
    return (b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', struct.pack('>IIBBBBB', side, side, 8, 0, 0, 0, 0))
            + chunk(b'IDAT', b''.join(parts)) + chunk(b'IEND', b''))


def test_png_bomb_is_refused_before_decoding(tmp_path):
    bomb = tmp_path / 'bomb.png'
    bomb.write_bytes(png_bomb(20000))
    assert bomb.stat().st_size < 1_000_000
    code = ('import resource, sys\n'
            'from openpano_ros.ros import conversions\n'
            f'data = open({str(bomb)!r}, "rb").read()\n'
            'before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n'
            'for limit in (None, (320, 272)):\n'
            '    try:\n'
            '        conversions.decode_compressed("png", data, max_size=limit)\n'
            '    except ValueError as exc:\n'
            '        print(exc)\n'
            'print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)\n')
    env = {**os.environ, 'PYTHONPATH': str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', '')}
    lines = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                           check=True).stdout.splitlines()
    assert lines[0].startswith('compressed image declares 20000x20000, expected at most 16384x16384')
    assert lines[1].startswith('compressed image declares 20000x20000, expected at most 320x272')
    assert int(lines[2]) < 20_000  # KiB of peak RSS growth (decoding would take 400 MB)


def test_oversized_image_in_a_bag_is_refused_with_topic_size_and_expected(bag_rig, tmp_path, capsys):
    stamps = rb.stamps(5)
    bomb = rb.compressed_msg(bag_rig['images'][0][2], stamps[3], 'cam2', 'png')
    bomb.data = np.frombuffer(png_bomb(20000), np.uint8)
    topics = [t + '/compressed' for t in TOPICS]
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(
        topics, stamps, bag_rig['images'], kind='png', replace={(3, 2): rb.serialize(bomb, rb.COMPRESSED)}))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert replay(bag_rig, bag, tmp_path / 'out', '--stats', str(tmp_path / 'stats.json')) == 0
    err = capsys.readouterr().err
    assert f'{topics[2]} at stamp {format_stamp(stamps[3])}: cam2 ({topics[2]}): image is 20000x20000, ' \
           f'calibration resolution is 320x272' in err
    assert rosbags_stamps(tmp_path / 'out')['/pano/erp'] == [s for k, s in enumerate(stamps) if k != 3]
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['errors']['count'] == 1 and stats['groups']['skipped'] == 1
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB
