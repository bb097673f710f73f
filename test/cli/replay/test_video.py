"""`openpano replay --video`: 360-degree MP4 from synthetic bags, checked with readers independent of the writer.

FFmpeg (through PyAV) decodes the frames and reports the spherical side data it parsed from the V2
boxes; a minimal ISOBMFF parser of this file (not spherical_mp4's) finds the boxes and the V1 XML.
"""
import csv
import glob
import json
import struct
import xml.etree.ElementTree as ET
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest

av = pytest.importorskip('av')

from support import nav_synthetic as syn  # noqa: E402 (after the importorskip of av)
from support import replay_bags as rb  # noqa: E402 (after the importorskip of av)

from openpano_ros.cli.main import main  # noqa: E402 (after the importorskip of av)
from openpano_ros.cli.replay import spherical_mp4  # noqa: E402 (after the importorskip of av)

TOPICS = [f'/pano/cam{i}/image_raw' for i in range(4)]
V1_UUID = bytes.fromhex('ffcc8263f8554a938814587a02521fdd')
GSPHERICAL = '{http://ns.google.com/videos/1.0/spherical/}'
AV_SPHERICAL_EQUIRECTANGULAR, AV_SPHERICAL_EQUIRECTANGULAR_TILE = 0, 2  # libavutil/spherical.h


# -- an independent minimal box reader
def boxes(data: bytes, start: int = 0, end: int | None = None):
    """(type, payload start, payload end) of the boxes in data[start:end]."""
    end = len(data) if end is None else end
    out, pos = [], start
    while pos + 8 <= end:
        size, kind = struct.unpack('>I4s', data[pos:pos + 8])
        head = 8
        if size == 1:
            size, head = struct.unpack('>Q', data[pos + 8:pos + 16])[0], 16
        elif size == 0:
            size = end - pos
        out.append((kind.decode('latin-1'), pos + head, pos + size))
        pos += size
    return out


def child(data, parent, kind, skip=0):
    return [b for b in boxes(data, parent[1] + skip, parent[2]) if b[0] == kind]


def video_trak(data):
    moov = next(b for b in boxes(data) if b[0] == 'moov')
    for trak in child(data, moov, 'trak'):
        mdia = child(data, trak, 'mdia')[0]
        hdlr = child(data, mdia, 'hdlr')[0]
        if data[hdlr[1] + 8:hdlr[1] + 12] == b'vide':
            return trak, mdia
    raise AssertionError('no video track')


def sample_entry(data, mdia, kind):
    stbl = child(data, child(data, child(data, mdia, 'minf')[0], 'stbl')[0], 'stsd')[0]
    entry = child(data, stbl, kind, skip=8)[0]  # stsd: version/flags + entry count
    return entry, [b[0] for b in boxes(data, entry[1] + 78, entry[2])]  # VisualSampleEntry: 78 bytes of fields


def check_spherical_boxes(path: Path, entry_kind: str) -> ET.Element:
    data = path.read_bytes()
    trak, mdia = video_trak(data)
    entry, kinds = sample_entry(data, mdia, entry_kind)
    config = 'avcC' if entry_kind == 'avc1' else 'hvcC'
    assert kinds.index(config) < kinds.index('st3d') < kinds.index('sv3d'), kinds
    st3d = child(data, entry, 'st3d', skip=78)[0]
    assert data[st3d[1]:st3d[2]] == b'\0\0\0\0\0'  # FullBox v0, stereo_mode 0 (mono)
    sv3d = child(data, entry, 'sv3d', skip=78)[0]
    svhd = child(data, sv3d, 'svhd')[0]
    assert data[svhd[1] + 4:svhd[2]].rstrip(b'\0').decode().startswith('openpano_ros')
    proj = child(data, sv3d, 'proj')[0]
    prhd, equi = child(data, proj, 'prhd')[0], child(data, proj, 'equi')[0]
    assert struct.unpack('>iii', data[prhd[1] + 4:prhd[2]]) == (0, 0, 0)
    assert struct.unpack('>IIII', data[equi[1] + 4:equi[2]]) == (0, 0, 0, 0)  # full sphere, no crop
    uuids = [b for b in child(data, trak, 'uuid') if data[b[1]:b[1] + 16] == V1_UUID]
    assert len(uuids) == 1
    xml = ET.fromstring(data[uuids[0][1] + 16:uuids[0][2]].decode('utf-8'))
    values = {el.tag.replace(GSPHERICAL, ''): (el.text or '').strip() for el in xml}
    assert values['ProjectionType'] == 'equirectangular'
    assert values['Spherical'] == 'true' and values['Stitched'] == 'true'
    assert values['StitchingSoftware'].startswith('openpano_ros') and values['SourceCount'] == '4'
    return xml


def decode(path: Path):
    """(pts seconds, RGB frame, frame side data types, spherical projection) of every frame."""
    out = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            side = {sd.type.name: bytes(sd) for sd in frame.side_data.values()}
            projection = (struct.unpack('<i', side['SPHERICAL'][:4])[0] if 'SPHERICAL' in side else None)
            out.append((float(frame.pts * frame.time_base), frame.to_ndarray(format='rgb24'), projection))
        return out, stream.codec_context.name


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / mse))


def read_csv(path: Path) -> list[dict]:
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def test_cfr_video_at_the_default_erp_size_repeats_dropped_groups(bag_rig, tmp_path):
    """CFR 20 Hz at 1280x640: one frame per 50-ms slot, a missing group repeats the frame before;
    FFmpeg sees equirectangular V2 metadata, the V1 XML says equirectangular, and the middle
    frame is within the codec's error of the ERP PNG of its group."""
    stamps = rb.stamps(9)
    missing = {3, 5, 6}  # incomplete groups: camera 1 of group 3, ... left out
    bag = rb.write_records(tmp_path / 'seq', rb.camera_records(TOPICS, stamps, bag_rig['images'],
                                                               skip={(k, k % 4) for k in missing}))
    video, png = tmp_path / 'pano.mp4', tmp_path / 'png'
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--video', str(video), '--png-dir', str(png),
               '--method', 'fixed_feather', '--stats', str(tmp_path / 'stats.json'), '--no-progress'])
    assert rc == 0
    frames, codec = decode(video)
    assert codec == 'h264'
    assert len(frames) == 9
    assert all(f.shape == (640, 1280, 3) for _, f, _ in frames)
    assert [t for t, _, _ in frames] == pytest.approx([k / 20 for k in range(9)], abs=1e-6)
    assert {p for _, _, p in frames} <= {AV_SPHERICAL_EQUIRECTANGULAR, AV_SPHERICAL_EQUIRECTANGULAR_TILE}
    assert frames[0][2] == AV_SPHERICAL_EQUIRECTANGULAR
    check_spherical_boxes(video, 'avc1')
    stats = json.loads((tmp_path / 'stats.json').read_text())['video']
    assert (stats['frames'], stats['groups'], stats['repeated'], stats['collided']) == (9, 6, 3, 0)
    assert stats['timing'] == 'cfr' and stats['crf'] == 18
    rows = read_csv(tmp_path / 'pano.csv')
    shown = [0, 1, 2, 2, 4, 4, 4, 7, 8]  # the group each frame shows
    assert [int(r['group_stamp_ns']) for r in rows] == [stamps[k] for k in shown]
    assert [r['repeated'] for r in rows] == ['0', '0', '0', '1', '0', '1', '1', '0', '0']
    pngs = {int(Path(p).stem): p for p in glob.glob(str(png / '*.png'))}
    assert sorted(pngs) == [s for k, s in enumerate(stamps) if k not in missing]
    reference = cv2.cvtColor(cv2.imread(pngs[stamps[4]]), cv2.COLOR_BGR2RGB)
    assert psnr(frames[4][1], reference) >= 35.0  # the middle frame, group 4
    assert psnr(frames[6][1], reference) >= 35.0  # ... and its repeats
    last = cv2.cvtColor(cv2.imread(pngs[stamps[8]]), cv2.COLOR_BGR2RGB)
    assert psnr(frames[8][1], last) >= 35.0


def test_vfr_h265_video_keeps_the_exact_stamps(bag_rig, tmp_path):
    """--video-timing stamps: one frame per written group at its own stamp (jittered, with gaps), H.265
    in an hvc1 sample entry with the same metadata."""
    jitter = [0, 3, -4, 11, 0, -7, 2, 9, -2, 5]
    stamps = [s + j * 1_000_000 for s, j in zip(rb.stamps(10), jitter)]
    missing = {2, 6, 7}
    bag = rb.write_records(tmp_path / 'seq', rb.camera_records(TOPICS, stamps, bag_rig['images'],
                                                               skip={(k, 0) for k in missing}))
    video = tmp_path / 'out' / 'vfr.mp4'
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--video', str(video), '--video-timing', 'stamps',
               '--video-codec', 'h265', '--video-quality', '20', '--method', 'fixed_feather',
               '--stats', str(tmp_path / 'stats.json'), '--erp-size', '320', '160', '--no-progress'])
    assert rc == 0
    written = [s for k, s in enumerate(stamps) if k not in missing]
    frames, codec = decode(video)
    assert codec == 'hevc' and len(frames) == len(written)
    assert all(f.shape == (160, 320, 3) for _, f, _ in frames)
    expected = [(s - written[0]) * 1e-9 for s in written]
    assert [t for t, _, _ in frames] == pytest.approx(expected, abs=1.0 / 90000)
    assert frames[0][2] == AV_SPHERICAL_EQUIRECTANGULAR
    check_spherical_boxes(video, 'hvc1')
    stats = json.loads((tmp_path / 'stats.json').read_text())['video']
    assert stats['timing'] == 'stamps' and stats['repeated'] == 0 and stats['frames'] == 7
    rows = read_csv(video.with_suffix('.csv'))
    assert [int(r['group_stamp_ns']) for r in rows] == written
    assert [float(r['time_s']) for r in rows] == pytest.approx(expected, abs=1e-5)


def test_export_gains_the_video_with_navigation_and_gpx(bag_rig, tmp_path):
    flight = syn.Flight()
    flight.write_tlog(str(tmp_path / 'flight.tlog'))
    stamps = flight.group_stamps_ns(rate=20.0)[100:106]
    bag = rb.write_records(tmp_path / 'seq_01', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    export = tmp_path / 'dataset'
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--export', str(export), '--video', '--video-gpx',
               '--video-preset', 'veryfast', '--mavlink', str(tmp_path / 'flight.tlog'), '--clock', 'fixed',
               '--clock-a', repr(flight.a), '--clock-b', repr(flight.b), '--method', 'fixed_feather',
               '--erp-size', '320', '160', '--no-progress'])
    assert rc == 0
    seq = export / 'seq_01'
    frames, _ = decode(seq / 'pano.mp4')
    assert len(frames) == 6
    manifest = json.loads((seq / 'manifest.json').read_text())
    assert manifest['files']['video'] == 'pano.mp4' and manifest['files']['video_frames'] == 'pano.csv'
    assert manifest['files']['video_gpx'] == 'pano.gpx'
    rows = read_csv(seq / 'pano.csv')
    assert [int(r['group_stamp_ns']) for r in rows] == stamps and {r['status'] for r in rows} == {'ok'}
    got = np.array([[float(r[k]) for k in ('px', 'py', 'pz')] for r in rows])
    assert np.abs(got - syn.position_enu(flight.nav_time(np.array(stamps) * 1e-9))).max() < 0.01
    gpx = ET.parse(seq / 'pano.gpx').getroot()
    points = gpx.findall('.//{http://www.topografix.com/GPX/1/1}trkpt')
    assert len(points) == 6
    assert [float(p.get('lat')) for p in points] == pytest.approx([float(r['lat']) for r in rows], abs=1e-7)
    stats = json.loads((seq / 'stats.json').read_text())
    assert stats['video']['frames'] == 6 and stats['video']['gpx_points'] == 6


def _encode(path: Path, n: int, faststart: bool) -> None:
    with av.open(str(path), 'w', options={'movflags': '+faststart'} if faststart else {}) as container:
        stream = container.add_stream('libx264', rate=20)
        stream.width, stream.height, stream.pix_fmt = 64, 32, 'yuv420p'
        stream.codec_context.time_base = Fraction(1, 20)
        for k in range(n):
            image = np.zeros((32, 64, 3), np.uint8)
            image[:, (3 * k) % 64:] = (40 * k % 256, 255, 0)
            frame = av.VideoFrame.from_ndarray(image, format='rgb24')
            frame.pts = k
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_injection_moves_chunk_offsets_when_moov_precedes_mdat(tmp_path):
    """A fast-start file (moov first): after the rewrite every chunk offset still points at its
    frame, so the decoded frames are those of the same file without metadata (each file against itself:
    two encodes of the same frames need not be equal byte for byte)."""
    plain, fast = tmp_path / 'plain.mp4', tmp_path / 'fast.mp4'
    _encode(plain, 12, False)
    _encode(fast, 12, True)
    data = fast.read_bytes()
    order = [b[0] for b in boxes(data)]
    assert order.index('moov') < order.index('mdat')
    before = {path: [f for _, f, _ in decode(path)[0]] for path in (fast, plain)}
    info = spherical_mp4.SphericalInfo(software='openpano_ros test', source_count=4)
    spherical_mp4.inject_spherical(fast, info)
    spherical_mp4.inject_spherical(plain, info)
    spherical_mp4.inject_spherical(plain, info)  # again: the boxes are replaced, not doubled
    for path in (fast, plain):
        frames, _ = decode(path)
        assert len(frames) == 12 and all(np.array_equal(a, f) for a, (_, f, _) in zip(before[path], frames))
        assert {p for _, _, p in frames} == {AV_SPHERICAL_EQUIRECTANGULAR}
        check_spherical_boxes(path, 'avc1')


def test_chunk_offsets_past_4_gib_become_co64():
    table = spherical_mp4.Box(b'stco', struct.pack('>II', 0, 2) + struct.pack('>II', 100, 0xFFFFFF00))
    moov = spherical_mp4.Box(b'moov', children=[spherical_mp4.Box(b'stbl', children=[table])])
    spherical_mp4.shift_chunk_offsets(moov, 0x200)
    moved = moov.children[0].children[0]
    assert moved.type == b'co64'
    assert struct.unpack('>II', moved.payload[:8]) == (0, 2)
    assert struct.unpack('>QQ', moved.payload[8:]) == (100 + 0x200, 0xFFFFFF00 + 0x200)


def test_a_replay_needs_an_output_and_an_even_erp(bag_rig, tmp_path, capsys):
    bag = rb.write_records(tmp_path / 'seq', rb.camera_records(TOPICS, rb.stamps(2), bag_rig['images']))
    assert main(['replay', str(bag), '--calib', str(bag_rig['chain'])]) == 2
    assert 'no output: give --out' in capsys.readouterr().err
    assert main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--video']) == 2
    assert '--video needs a file name' in capsys.readouterr().err
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--video', str(tmp_path / 'v.mp4'),
               '--erp-size', '321', '160', '--no-progress'])
    assert rc == 2 and 'must be even' in capsys.readouterr().err
    assert not (tmp_path / 'v.mp4').exists()
