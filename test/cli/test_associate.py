"""`openpano associate`: one CSV row per image group of a bag, with its status."""
import csv

import numpy as np
import pytest
from support import nav_bag
from support import nav_synthetic as syn

from openpano_ros.cli.main import main
from openpano_ros.ros.bag_io import camchain_topics, read_group_stamps

CAMS = [f'/cam{i}/image_raw' for i in range(4)]


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp('assoc')
    flight = syn.Flight(gaps=[(30.0, 30.25)], no_fix=[(40.0, 42.0)])
    flight.write_tlog(str(root / 'flight.tlog'))
    stamps = flight.group_stamps_ns(rate=10.0)
    before = int(flight.image_time(flight.t0 - 2.0) * 1e9)
    msgs = [(topic, 'sensor_msgs/msg/Image', nav_bag.image(s, topic))
            for s in [before, *stamps] for topic in CAMS]
    msgs.append((CAMS[0], 'sensor_msgs/msg/Image', nav_bag.image(stamps[5] + 1000, CAMS[0])))
    msgs += [('/extra/compressed', 'sensor_msgs/msg/CompressedImage',
              nav_bag.compressed(s, 'x')) for s in stamps[::2]]
    t_img, w_img = flight.image_gyro()
    msgs += [('/imu', 'sensor_msgs/msg/Imu', nav_bag.imu(int(round(t * 1e9)), w))
             for t, w in zip(t_img, w_img)]
    nav_bag.write_bag(str(root / 'bag'), msgs)
    chain = root / 'camchain.yaml'
    chain.write_text(''.join(f'cam{i}:\n  camera_model: omni\n  rostopic: {t}\n'
                             for i, t in enumerate(CAMS)))
    return flight, root, [before, *stamps]


def _rows(path):
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def test_group_stamps_from_camchain_and_all_image_topics(dataset):
    _, root, stamps = dataset
    assert camchain_topics(root / 'camchain.yaml') == CAMS
    groups = read_group_stamps(root / 'bag', CAMS)
    assert groups.stamps_ns == stamps and groups.incomplete == 1
    everything = read_group_stamps(root / 'bag')
    assert everything.topics == sorted([*CAMS, '/extra/compressed'])
    assert everything.stamps_ns == stamps[1::2]
    with pytest.raises(ValueError, match='/nope'):
        read_group_stamps(root / 'bag', ['/nope'])


def test_associate_fit_writes_one_row_per_group(dataset, capsys):
    flight, root, stamps = dataset
    out = root / 'nav.csv'
    rc = main(['associate', '--bag', str(root / 'bag'), '--mavlink', str(root / 'flight.tlog'),
               '--out', str(out), '--calib', str(root / 'camchain.yaml'), '--clock', 'fit',
               '--imu-topic', '/imu'])
    assert rc == 0
    assert 'clock fit' in capsys.readouterr().out
    rows = _rows(out)
    assert [int(r['group_stamp_ns']) for r in rows] == stamps
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    status = [r['status'] for r in rows]
    expected = ['outside' if t < flight.t0 else 'gap' if 29.98 < t < 30.27 else 'ok'
                for t in t_nav]
    assert status == expected and 'gap' in status
    fix = [r['fix_status'] for r in rows]
    assert fix[0] == 'outside' and 'no_fix' in fix
    ok = [i for i, s in enumerate(status) if s == 'ok']
    pos = np.array([[float(rows[i][k]) for k in ('px', 'py', 'pz')] for i in ok])
    assert np.abs(pos - syn.position_enu(t_nav[ok])).max() < 0.01
    first = rows[ok[0]]
    assert int(first['nav_stamp_prev_ns']) <= t_nav[ok[0]] * 1e9 <= int(first['nav_stamp_next_ns'])
    assert rows[0]['px'] == '' and rows[0]['nav_stamp_prev_ns'] == ''
    assert int(rows[ok[0]]['fix_type']) == 3 and float(rows[ok[0]]['h_acc']) == 0.8


def test_associate_direct_boot_clock_is_all_outside_and_fails(dataset, capsys):
    _, root, stamps = dataset
    out = root / 'direct.csv'
    assert main(['associate', '--bag', str(root / 'bag'), '--mavlink', str(root / 'flight.tlog'),
                 '--out', str(out), '--time-source', 'boot']) == 1
    assert f'no group associated: all {len(stamps) // 2} groups' in capsys.readouterr().err
    rows = _rows(out)
    assert len(rows) == len(stamps) // 2  # every image topic: only the shared stamps
    assert {r['status'] for r in rows} == {'outside'}


def test_associate_defaults_fit_the_host_stamps(dataset, capsys):
    flight, root, stamps = dataset
    out = root / 'auto.csv'
    assert main(['associate', '--bag', str(root / 'bag'), '--mavlink', str(root / 'flight.tlog'),
                 '--out', str(out), '--calib', str(root / 'camchain.yaml')]) == 0
    printed = capsys.readouterr().out
    assert 'clock host_envelope' in printed and 'SYSTEM_TIME not used' in printed  # 123 s off
    rows = _rows(out)
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    ok = [i for i, r in enumerate(rows) if r['status'] == 'ok']
    assert len(ok) == len(stamps) - 1 - 3  # the group before the flight, three in the gap
    pos = np.array([[float(rows[i][k]) for k in ('px', 'py', 'pz')] for i in ok])
    assert np.abs(pos - syn.position_enu(t_nav[ok])).max() < 0.01


def test_associate_fit_without_imu_topic_is_an_error(dataset, capsys):
    _, root, _ = dataset
    rc = main(['associate', '--bag', str(root / 'bag'), '--mavlink', str(root / 'flight.tlog'),
               '--out', str(root / 'x.csv'), '--clock', 'fit'])
    assert rc == 2 and '--imu-topic' in capsys.readouterr().err
