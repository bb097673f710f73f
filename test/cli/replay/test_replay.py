"""`openpano replay`: synthetic-rig bags (rosbags) -> ERP bag, PNGs, dataset export, statistics.

Scaled-down rig (0.25) and a 320x160 ERP keep every replay short.
"""
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from support import nav_synthetic as syn
from support import replay_bags as rb
from support.paths import REPO
from support.waiting import wait_until

from openpano_ros.cli.main import main
from openpano_ros.cli.power import PowerSampler, find_channel
from openpano_ros.cli.replay.report import Progress
from openpano_ros.core.pipeline.settings import DEFAULT_METHOD
from openpano_ros.ros import bag_io, cdr
from openpano_ros.ros.bag_io import format_stamp

TOPICS = [f'/pano/cam{i}/image_raw' for i in range(4)]
CUSTOM = ['/rig/front_left/image', '/rig/front_right/image', '/rig/rear_right/image', '/rig/rear_left/image']
SMALL = ['--erp-size', '320', '160', '--no-progress']


@pytest.fixture(scope='module')
def custom_chain(tmp_path_factory):
    """The scaled camchain with the topics of another rig (CUSTOM)."""
    return rb.scaled_camchain(tmp_path_factory.mktemp('replay') / 'custom.yaml', CUSTOM)


def read_bag(path):
    """topic -> list of (bag time, header stamp, message)."""
    out = {}
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            out.setdefault(conn.topic, []).append((t, stamp, msg))
    return out


def test_roundtrip_raw_mcap(bag_rig, tmp_path, capsys):
    stamps = rb.stamps(10)
    other = ('/other', rb.IMAGE, stamps[0], rb.serialize(rb.image_msg(bag_rig['images'][0][0], 1), rb.IMAGE))
    records = rb.camera_records(TOPICS, stamps, bag_rig['images'], skip={(4, 2)})
    bag = rb.write_records(tmp_path / 'in', records + [other])
    out = tmp_path / 'out'
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(out), '--fast',
               '--png-dir', str(tmp_path / 'png'), '--stats', str(tmp_path / 'stats.json'), *SMALL])
    assert rc == 0
    complete = [s for k, s in enumerate(stamps) if k != 4]
    topics = read_bag(out)
    assert sorted(topics) == ['/pano/erp']
    erps = topics['/pano/erp']
    assert [s for _, s, _ in erps] == complete and [t for t, _, _ in erps] == complete
    msg = erps[0][2]
    assert (msg.height, msg.width, msg.encoding, msg.step) == (160, 320, 'rgb8', 960)
    assert msg.header.frame_id == 'pano_body' and len(msg.data) == 160 * 320 * 3
    assert sorted(p.name for p in (tmp_path / 'png').iterdir()) == [f'{s:019d}.png' for s in complete]
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['groups']['written'] == 9 and stats['groups']['incomplete'] == 1
    assert stats['drop_percent'] == 0 and stats['mode'] == 'fast' and stats['method'] == DEFAULT_METHOD
    assert stats['latency_ms']['median'] > 0 and stats['peak_rss_mb'] > 10
    assert set(stats['radius_switches']['per_overlap']) == {'0', '1', '2', '3'}
    assert '9 ERPs from 9 groups (1 incomplete' in capsys.readouterr().out


def test_roundtrip_compressed_sqlite3_custom_topics(bag_rig, custom_chain, tmp_path):
    stamps = rb.stamps(6, start=rb.STAMP0 + 123_456)
    # the camchain names /rig/*/image; the recorder wrote image_transport's <topic>/compressed
    records = rb.camera_records([t + '/compressed' for t in CUSTOM], stamps, bag_rig['images'], kind='jpeg')
    bag = rb.write_records(tmp_path / 'in', records, storage='sqlite3')
    config = tmp_path / 'stitcher.yaml'
    config.write_text('stitcher:\n  ros__parameters:\n    method: "fixed_feather"\n    erp_width: 200\n'
                      '    erp_height: 100\n    queue_size: 3\n    publish_compressed: true\n')
    out = tmp_path / 'out'
    rc = main(['replay', str(bag), '--calib', str(custom_chain), '--out', str(out), '--config', str(config),
               '--storage', 'sqlite3', '--stats', str(tmp_path / 'stats.json'), '--no-progress'])
    assert rc == 0
    assert list(out.glob('*.db3')) and not list(out.glob('*.mcap'))
    topics = read_bag(out)
    assert [s for _, s, _ in topics['/pano/erp']] == stamps
    assert [s for _, s, _ in topics['/pano/erp/compressed']] == stamps
    assert (topics['/pano/erp'][0][2].width, topics['/pano/erp'][0][2].height) == (200, 100)
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['method'] == 'fixed_feather' and stats['camera_topics'] == [t + '/compressed' for t in CUSTOM]
    assert stats['groups']['incomplete'] == 0 and stats['groups']['written'] == 6


def test_rate_20_replay_of_200_groups_measures_drop_and_latency(bag_rig, tmp_path):
    stamps = rb.stamps(200)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images'], kind='jpeg'))
    stats_path = tmp_path / 'stats.json'
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'), '--rate', '20',
               '--method', 'fixed_feather', '--stats', str(stats_path), *SMALL])
    assert rc == 0
    stats = json.loads(stats_path.read_text())
    assert stats['mode'] == 'rate' and stats['rate_hz'] == 20
    assert stats['drop_percent'] == 0 and stats['dropped'] == 0 and stats['groups']['written'] == 200
    assert 18.5 < stats['input_rate_hz'] < 21.0 and 17.0 < stats['output_rate_hz'] < 23.0
    lat = stats['latency_ms']
    assert 0 < lat['median'] <= lat['p95'] < 1000
    assert isinstance(stats['late'], int)
    assert [s for _, s, _ in read_bag(tmp_path / 'out')['/pano/erp']] == stamps


def test_rate_faster_than_the_method_drops_oldest(bag_rig, tmp_path):
    stamps = rb.stamps(40)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'), '--rate', '1000',
               '--method', 'ours', '--stats', str(tmp_path / 'stats.json'), *SMALL])
    assert rc == 0
    stats = json.loads((tmp_path / 'stats.json').read_text())
    written = [s for _, s, _ in read_bag(tmp_path / 'out')['/pano/erp']]
    assert stats['dropped'] > 0 and stats['dropped'] + len(written) == 40
    assert stats['drop_percent'] == pytest.approx(100 * stats['dropped'] / 40)
    assert written == sorted(written) and set(written) <= set(stamps)


def test_sigint_leaves_a_readable_partial_bag(bag_rig, tmp_path):
    stamps = rb.stamps(80)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    out, png = tmp_path / 'out', tmp_path / 'png'
    env = {**os.environ, 'PYTHONPATH': str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', '')}
    proc = subprocess.Popen([sys.executable, '-m', 'openpano_ros.cli.main', 'replay', str(bag),
                             '--calib', str(bag_rig['chain']),
                             '--out', str(out), '--rate', '5', '--method', 'fixed_feather', '--png-dir', str(png),
                             '--stats', str(tmp_path / 'stats.json'), *SMALL],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if png.is_dir() and len(list(png.glob('*.png'))) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert 'interrupted' in err and 'Traceback' not in err
    written = [s for _, s, _ in read_bag(out)['/pano/erp']]
    assert 3 <= len(written) < 80
    assert written == stamps[:len(written)]
    assert len(list(png.glob('*.png'))) == len(written)
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['interrupted'] is True and stats['groups']['written'] == len(written)


def test_corrupt_message_and_bad_jpeg_are_named_and_skipped(bag_rig, tmp_path, capsys):
    stamps = rb.stamps(8)
    topics = [t + '/compressed' for t in TOPICS]
    good = rb.camera_records(topics, stamps, bag_rig['images'], kind='jpeg')
    bad_jpeg = rb.compressed_msg(bag_rig['images'][0][2], stamps[5], 'cam2')
    bad_jpeg.data = np.frombuffer(b'\xff\xd8\xff\xe0 not really a jpeg', np.uint8)
    replace = {(2, 1): next(r[3] for r in good if r[0] == topics[1] and r[2] == stamps[2] + 1000)[:64],
               (5, 2): rb.serialize(bad_jpeg, rb.COMPRESSED)}
    records = rb.camera_records(topics, stamps, bag_rig['images'], kind='jpeg', replace=replace)
    bag = rb.write_records(tmp_path / 'in', records)
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'),
               '--method', 'fixed_feather', '--stats', str(tmp_path / 'stats.json'), *SMALL])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f'{topics[1]} at stamp {format_stamp(stamps[2])}: corrupt sensor_msgs/msg/CompressedImage' in err
    assert f'{topics[2]} at stamp {format_stamp(stamps[5])}: cannot decode compressed image' in err
    assert 'Traceback' not in err
    written = [s for _, s, _ in read_bag(tmp_path / 'out')['/pano/erp']]
    assert written == [s for k, s in enumerate(stamps) if k not in (2, 5)]
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['errors']['count'] == 2 and stats['groups']['skipped'] == 2


def test_missing_camera_topic_is_a_named_error(bag_rig, tmp_path):
    stamps = rb.stamps(2)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS[:3] + ['/wrong'], stamps, bag_rig['images']))
    result = subprocess.run([sys.executable, '-m', 'openpano_ros.cli.main', 'replay', str(bag), '--calib',
                             str(bag_rig['chain']), '--out', str(tmp_path / 'out'), *SMALL],
                            capture_output=True, text=True, cwd=REPO, timeout=120)
    assert result.returncode == 2
    assert f'camera topic {TOPICS[3]} (cam3) not found' in result.stderr
    assert '/wrong' in result.stderr and 'Traceback' not in result.stderr
    assert not (tmp_path / 'out').exists()
    # explicit topics replace the camchain's
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'),
               '--topics', *TOPICS[:3], '/wrong', '--method', 'fixed_feather', *SMALL])
    assert rc == 0 and [s for _, s, _ in read_bag(tmp_path / 'out')['/pano/erp']] == stamps


def _fake_ina3221(root: Path, watts_channel1: tuple[int, int] = (5000, 2000)) -> Path:
    hwmon = root / '1-0040' / 'hwmon' / 'hwmon3'
    hwmon.mkdir(parents=True)
    for index, (label, mv, ma) in enumerate([('VDD_IN', *watts_channel1), ('VDD_CPU_GPU_CV', 5000, 500)], 1):
        (hwmon / f'in{index}_label').write_text(label + '\n')
        (hwmon / f'in{index}_input').write_text(f'{mv}\n')
        (hwmon / f'curr{index}_input').write_text(f'{ma}\n')
    return root


def test_power_sampler_reads_vdd_in(tmp_path):
    root = _fake_ina3221(tmp_path / 'ina3221')
    channel = find_channel(root)
    assert channel is not None and channel.voltage.name == 'in1_input' and channel.read_w() == pytest.approx(10.0)
    assert find_channel(root, 'VDD_NOPE') is None
    sampler = PowerSampler(channel, 0.02).start()
    wait_until(lambda: len(sampler.samples) >= 5)
    sampler.stop()
    summary = sampler.summary(outputs=4)
    assert summary['samples'] >= 5 and summary['mean_w'] == pytest.approx(10.0)
    assert summary['energy_j'] == pytest.approx(10.0 * summary['duration_s'])
    assert summary['j_per_output'] == pytest.approx(summary['energy_j'] / 4)


def test_dataset_export_with_navigation_and_power(bag_rig, tmp_path):
    flight = syn.Flight()
    flight.write_tlog(str(tmp_path / 'flight.tlog'))
    stamps = flight.group_stamps_ns(rate=20.0)[100:106]
    bag = rb.write_records(tmp_path / 'seq_01', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    power = _fake_ina3221(tmp_path / 'ina3221', (5000, 1000))
    export = tmp_path / 'dataset'
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'),
               '--method', 'fixed_feather', '--export', str(export), '--export-raw', '--image-format', 'jpg',
               '--mavlink', str(tmp_path / 'flight.tlog'), '--clock', 'fixed', '--clock-a', repr(flight.a),
               '--clock-b', repr(flight.b), '--power-sysfs', str(power), '--sectors', '2', *SMALL])
    assert rc == 0
    seq = export / 'seq_01'
    names = [f'{s:019d}.jpg' for s in stamps]
    assert sorted(p.name for p in (seq / 'erp').iterdir()) == names
    assert sorted(p.name for p in (seq / 'raw' / 'cam3').iterdir()) == names
    assert (seq / 'calib' / 'chain.yaml').read_text() == bag_rig['chain'].read_text()
    with open(seq / 'nav.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    assert [int(r['group_stamp_ns']) for r in rows] == stamps and {r['status'] for r in rows} == {'ok'}
    manifest = json.loads((seq / 'manifest.json').read_text())
    assert manifest['source_bag']['name'] == 'seq_01' and manifest['source_bag']['storage'] == 'mcap'
    assert manifest['method'] == 'fixed_feather' and manifest['software']['version']
    assert manifest['counts']['erp'] == 6 and manifest['counts']['nav_rows'] == 6
    assert manifest['stamps_ns'] == {'first': stamps[0], 'last': stamps[-1]}
    # --fast (the default): full quality, accepted layers at the accepting group
    assert manifest['parameters']['mode'] == 'fast' and manifest['parameters']['deadline_ms'] == 0.0
    assert manifest['parameters']['layer_builds'] == 'render'
    stats = json.loads((seq / 'stats.json').read_text())
    assert stats['power']['mean_w'] == pytest.approx(5.0)
    assert stats['power']['j_per_output'] == pytest.approx(stats['power']['energy_j'] / 6)
    topics = read_bag(tmp_path / 'out')
    poses = topics['/pano/nav/pose']
    assert [s for _, s, _ in poses] == stamps and [s for _, s, _ in topics['/pano/nav/fix']] == stamps
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    got = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, _, m in poses])
    assert np.abs(got - syn.position_enu(t_nav)).max() < 0.01
    assert len(topics['/pano/sector1/image_raw']) == 6 and len(topics['/pano/sector1/camera_info']) == 6


def test_the_flight_log_gives_each_group_the_rig_pose_and_depth_moves_with_it(bag_rig, tmp_path):
    """With --mavlink each group carries the logged pose (through rig_mounting), as the node's
    groups do from /pano/nav/pose: `depth` then carries its accepted maps along the flight."""
    flight = syn.Flight()
    flight.write_tlog(str(tmp_path / 'flight.tlog'))
    stamps = flight.group_stamps_ns(rate=20.0)[100:112]
    bag = rb.write_records(tmp_path / 'seq', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    nav = ['--mavlink', str(tmp_path / 'flight.tlog'), '--clock', 'fixed', '--clock-a', repr(flight.a),
           '--clock-b', repr(flight.b)]
    stats = {}
    for name, extra in (('with', nav), ('without', [])):
        rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / f'out_{name}'),
                   '--method', 'depth', '--sync-jobs', '--stats', str(tmp_path / f'{name}.json'), *extra, *SMALL])
        assert rc == 0
        stats[name] = json.loads((tmp_path / f'{name}.json').read_text())
    assert stats['with']['groups_with_pose'] == 12 and stats['without']['groups_with_pose'] == 0
    assert stats['with']['jobs']['accepted_by_kind']['transport'] >= 3
    assert stats['without']['jobs']['accepted_by_kind']['transport'] == 0
    assert stats['with']['jobs']['accepted_by_kind']['depth'] >= 2


def test_poses_recorded_in_the_bag_move_the_depth_and_garbage_poses_are_counted(bag_rig, tmp_path, capsys):
    """A bag recorded beside nav_bridge holds /pano/nav/pose: without --mavlink replay uses those."""
    stamps = rb.stamps(12)
    t = np.arange(12) * 0.05
    positions, attitudes = syn.position_enu(t + 20.0), syn.attitude_enu(t + 20.0)
    poses = [('/pano/nav/pose', 'geometry_msgs/msg/PoseStamped', s + 5_000_000,
              cdr.serialize_pose_stamped(s, 'map', p, q)) for s, p, q in zip(stamps, positions, attitudes)]
    poses.append(('/pano/nav/pose', 'geometry_msgs/msg/PoseStamped', stamps[3] + 6_000_000,
                  cdr.serialize_pose_stamped(stamps[3] + 1, 'map', positions[3], [0, 0, 0, 2.0])))
    poses.append(('/pano/nav/pose', 'geometry_msgs/msg/PoseStamped', stamps[5] + 6_000_000, b'\x00\x01\x00\x00\x07'))
    bag = rb.write_records(tmp_path / 'seq', rb.camera_records(TOPICS, stamps, bag_rig['images']) + poses)
    read, rejected = bag_io.read_poses(bag, '/pano/nav/pose')
    assert [s for s, _, _ in read] == stamps and rejected == 2
    assert np.allclose([p for _, p, _ in read], positions) and np.allclose([q for _, _, q in read], attitudes)
    assert bag_io.read_poses(bag, '/elsewhere') == ([], 0)
    assert bag_io.read_poses(bag, TOPICS[0]) == ([], 0)  # an image topic: named in one warning
    assert f'{TOPICS[0]} is sensor_msgs/msg/Image, not geometry_msgs/msg/PoseStamped' in capsys.readouterr().err
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'),
               '--method', 'depth', '--sync-jobs', '--stats', str(tmp_path / 'stats.json'), *SMALL])
    assert rc == 0
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['groups_with_pose'] == 12 and stats['poses_rejected'] == 2
    assert stats['jobs']['accepted_by_kind']['transport'] >= 3
    err = capsys.readouterr().err
    assert err.count('/pano/nav/pose at') == 2 and 'not a unit quaternion' in err and 'corrupt' in err


def test_folder_of_bags_in_parallel_processes(bag_rig, tmp_path):
    folder = tmp_path / 'bags'
    folder.mkdir()
    stamps = {'a': rb.stamps(3), 'b': rb.stamps(4, start=rb.STAMP0 + 10**9)}
    for name, s in stamps.items():
        rb.write_records(folder / name, rb.camera_records(TOPICS, s, bag_rig['images']))
    (folder / 'notes.txt').write_text('not a bag')
    out = tmp_path / 'out'
    rc = main(['replay', str(folder), '--calib', str(bag_rig['chain']), '--out', str(out), '--jobs', '2',
               '--method', 'fixed_feather', '--stats', str(tmp_path / 'all.json'), *SMALL])
    assert rc == 0
    for name, s in stamps.items():
        assert [st for _, st, _ in read_bag(out / name)['/pano/erp']] == s
        assert json.loads((out / f'{name}.stats.json').read_text())['groups']['written'] == len(s)
    summary = json.loads((tmp_path / 'all.json').read_text())
    assert sorted(Path(b['bag']).name for b in summary['bags']) == ['a', 'b']
    assert all(b['rc'] == 0 for b in summary['bags'])


def test_progress_line_shows_count_rate_and_eta():
    import io
    stream = io.StringIO()
    bar = Progress('replay', 10, True, stream)
    bar.start -= 1.0
    bar.update(4, force=True)
    text = stream.getvalue()
    assert text.startswith('\r') and '4/10 groups' in text and 'Hz' in text and 'ETA 00:0' in text
    off = io.StringIO()
    Progress('replay', 10, False, off).update(4, force=True)
    assert off.getvalue() == ''


def _replay_args(argv):
    from openpano_ros.cli.main import build_parser
    return build_parser().parse_args(['replay', *argv])


def test_config_builds_the_node_stitcher_and_unknown_keys_are_refused(bag_rig, tmp_path, capsys):
    """replay --config F resolves exactly the settings the node declares from F, and assembles the
    same scheduler and formation settings."""
    import rclpy
    from rclpy.parameter import Parameter

    from openpano_ros.cli.replay.options import resolve_settings
    from openpano_ros.core.pipeline.assembly import assemble
    from openpano_ros.core.pipeline.settings import read_params_file
    from openpano_ros.ros.nodes.stitcher import Stitcher

    text = (REPO / 'config' / 'stitcher.yaml').read_text()
    config = tmp_path / 'stitcher.yaml'
    config.write_text(text.replace('job_runner: "process"', 'job_runner: "thread"')
                      .replace('render_threads: 2', 'render_threads: 3').replace('radius_every: 5', 'radius_every: 4')
                      .replace('erp_width: 1280', 'erp_width: 320').replace('erp_height: 640', 'erp_height: 160')
                      .replace('calib: ""', f'calib: "{bag_rig["chain"]}"'))
    settings = resolve_settings(_replay_args(['bag', '--out', 'o', '--config', str(config)]))
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = Stitcher(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in read_params_file(config).items()])
        try:
            assert node.p == settings
            replayed = assemble(settings)
            try:
                for a, b in ((node.scheduler, replayed.scheduler),):
                    assert (a.radius_every, a.exposure_every, a.late_after_s, a.job_runner) == \
                        (b.radius_every, b.exposure_every, b.late_after_s, b.job_runner) == (4, 10, 0.1, 'thread')
                assert node.pipeline.formation_params == replayed.formation_params
                assert replayed.formation_params.render_threads == 3
                assert type(node.routing.formation) is type(replayed.routing.formation)
            finally:
                replayed.close()
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    config.write_text(text.replace('queue_size: 2', 'queue_sise: 2'))
    rc = main(['replay', 'missing_bag_is_not_reached', '--out', str(tmp_path / 'o'), '--config', str(config)])
    assert rc == 2
    assert f"{config}: unknown stitcher parameter 'queue_sise'" in capsys.readouterr().err


def test_paced_replay_warms_up_and_loses_no_group_at_start(bag_rig, tmp_path):
    stamps = rb.stamps(30)
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, stamps, bag_rig['images']))
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'), '--rate', '10',
               '--stats', str(tmp_path / 'stats.json'), *SMALL])
    assert rc == 0
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['lost_at_startup'] == 0 and stats['groups']['input'] == 30
    assert stats['groups']['written'] + stats['dropped'] == 30


def test_depth_at_20_hz_leaves_no_start_up_work_to_the_clock(bag_rig, tmp_path, monkeypatch):
    # issue 30: depth lost groups at start-up; the job processes' first estimates (imports, compiled
    # kernels, tables) and the layer builds of the first accepted state ran after the clock had started
    from openpano_ros.core.formation.methods.routing import RoutingFormation
    from openpano_ros.core.formation.runtime import layer_builds
    from openpano_ros.core.pipeline import job_process, scheduler
    events = []

    def recorded(name, function):
        def wrapper(*args, **kwargs):
            result = function(*args, **kwargs)
            events.append((name, time.monotonic(), args))
            return result
        return wrapper

    monkeypatch.setattr(layer_builds, '_timed', recorded('build', layer_builds._timed))
    monkeypatch.setattr(RoutingFormation, 'accept', recorded('accept', RoutingFormation.accept))
    monkeypatch.setattr(scheduler.ScheduledStitcher, 'warm_up', recorded('clock', scheduler.ScheduledStitcher.warm_up))
    monkeypatch.setattr(job_process.JobProcess, 'run', recorded('job', job_process.JobProcess.run))
    bag = rb.write_records(tmp_path / 'in', rb.camera_records(TOPICS, rb.stamps(60), bag_rig['images']))
    rc = main(['replay', str(bag), '--calib', str(bag_rig['chain']), '--out', str(tmp_path / 'out'), '--rate', '20',
               '--method', 'depth', '--stats', str(tmp_path / 'stats.json'), *SMALL])
    assert rc == 0
    stats = json.loads((tmp_path / 'stats.json').read_text())
    assert stats['groups']['input'] == 60
    assert stats['lost_at_startup'] == 0 and stats['dropped'] == stats['dropped_after_first_second']
    clock = next(t for name, t, _ in events if name == 'clock')
    before = {(args[0].lane, type(getattr(args[1], 'job', args[1])).__name__)
              for name, t, args in events if name == 'job' and t < clock}
    assert {('state', 'StateJob'), ('depth', 'DepthJob')} <= before
    first_accept = min([t for name, t, _ in events if name == 'accept' and t > clock], default=float('inf'))
    assert not [t for name, t, _ in events if name == 'build' and clock < t < first_accept]
