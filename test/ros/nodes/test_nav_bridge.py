"""nav_bridge node: one pose per group header with the group's stamp (log and live link)."""
import socket
import time

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from pymavlink import mavutil
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus
from std_msgs.msg import Header
from support import nav_synthetic as syn
from support.paths import CONFIG

from openpano_ros.ros.nodes.nav_bridge import PARAMETERS, NavBridge

NAV_BRIDGE_YAML = CONFIG / 'nav_bridge.yaml'


def test_config_file_matches_declared_parameters():
    params = yaml.safe_load(NAV_BRIDGE_YAML.read_text())['/**/nav_bridge']['ros__parameters']
    assert params == {s.name: s.default for s in PARAMETERS}
    for setting in PARAMETERS:
        assert setting.check(params[setting.name], str(NAV_BRIDGE_YAML)) == setting.default
    assert params['max_gap_s'] == 0.2


def _header(stamp_ns):
    h = Header(frame_id='pano_body')
    h.stamp.sec, h.stamp.nanosec = divmod(stamp_ns, 10**9)
    return h


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _spin_for(executor, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.01)


def _run(overrides, stamps, done, deadline_s=10.0, prepare=None):
    """Start the node, run prepare(probe, spin), publish one header per stamp, spin until
    done(received) or for at most deadline_s."""
    ctx = rclpy.Context()
    ctx.init()
    executor = SingleThreadedExecutor(context=ctx)
    node = probe = None
    got = {'pose': [], 'fix': [], 'status': [], 'diag': []}
    try:
        node = NavBridge(context=ctx, parameter_overrides=[Parameter(k, value=v)
                                                           for k, v in overrides.items()])
        probe = rclpy.create_node('nav_probe', context=ctx)
        pub = probe.create_publisher(Header, '/pano/group', QoSProfile(depth=100))
        for key, kind, topic in (('pose', PoseStamped, '/pano/nav/pose'),
                                 ('fix', NavSatFix, '/pano/nav/fix'),
                                 ('status', DiagnosticStatus, '/pano/nav/status'),
                                 ('diag', DiagnosticArray, '/diagnostics')):
            probe.create_subscription(kind, topic, got[key].append, QoSProfile(depth=100))
        executor.add_node(node)
        executor.add_node(probe)
        end = time.monotonic() + deadline_s
        while not pub.get_subscription_count() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        if prepare is not None:
            prepare(probe, lambda seconds: _spin_for(executor, seconds))
        for s in stamps:
            pub.publish(_header(s))
        while not done(got) and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        return got
    finally:
        for n in (node, probe):
            if n is not None:
                n.destroy_node()
        executor.shutdown()
        ctx.shutdown()


def test_log_source_publishes_one_pose_per_group(tmp_path):
    flight = syn.Flight(duration=10.0)
    flight.write_tlog(str(tmp_path / 'f.tlog'))
    inside = flight.group_stamps_ns()[::20]
    outside = int(flight.image_time(flight.t0 - 1.0) * 1e9)
    got = _run({'mavlink_url': str(tmp_path / 'f.tlog'), 'clock_mode': 'fixed',
                'clock_a': flight.a, 'clock_b': flight.b, 'diagnostics_period_s': 0.1},
               [*inside, outside],
               lambda g: len(g['status']) == len(inside) + 1 and g['diag'])
    assert [_stamp(p) for p in got['pose']] == inside
    assert {p.header.frame_id for p in got['pose']} == {'map'}
    t_nav = flight.nav_time(np.array(inside) * 1e-9)
    pos = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                    for p in got['pose']])
    assert np.abs(pos - syn.position_enu(t_nav)).max() < 0.01
    status = [{kv.key: kv.value for kv in s.values} for s in got['status']]
    assert [s['status'] for s in status] == ['ok'] * len(inside) + ['outside']
    assert [int(s['group_stamp']) for s in status] == [*inside, outside]
    assert int(status[0]['nav_stamp_prev']) <= t_nav[0] * 1e9 <= int(status[0]['nav_stamp_next'])
    assert [_stamp(f) for f in got['fix']] == [*inside, outside]
    assert got['fix'][0].status.status == NavSatStatus.STATUS_FIX
    assert got['fix'][-1].status.status == NavSatStatus.STATUS_NO_FIX
    assert got['fix'][0].position_covariance[0] == pytest.approx(0.64)
    diag = {kv.key: kv.value for kv in got['diag'][-1].status[0].values}
    assert int(diag['garbage_bytes']) == flight.written['garbage_bytes']
    assert diag['clock_mode'] == 'fixed'


def test_log_with_the_defaults_fits_the_host_stamps(tmp_path):
    """Issue 17's tlog (35 ppm, 1-6 ms latency, no SYSTEM_TIME, truncated) and no clock parameter."""
    flight = syn.Flight(a=1 + 35e-6, latency=(0.001, 0.006), system_time='none', truncate=7,
                        garbage=False, duration=10.0)
    flight.write_tlog(str(tmp_path / 'f.tlog'))
    inside = flight.group_stamps_ns()[::20]
    got = _run({'mavlink_url': str(tmp_path / 'f.tlog'), 'diagnostics_period_s': 0.1}, inside,
               lambda g: len(g['pose']) == len(inside) and g['diag'])
    assert [_stamp(p) for p in got['pose']] == inside
    pos = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                    for p in got['pose']])
    assert np.abs(pos - syn.position_enu(flight.nav_time(np.array(inside) * 1e-9))).max() < 0.01
    diag = got['diag'][-1].status[0]
    values = {kv.key: kv.value for kv in diag.values}
    assert diag.level == DiagnosticStatus.OK and values['clock_mode'] == 'host_envelope'
    assert abs(float(values['clock_drift_ppm']) - 35.0) < 5.0
    assert values['truncated'] == '1' and values['sessions'] == '1'
    for key in ('unknown', 'skipped', 'reboots', 'rejected_position', 'rejected_quaternion',
                'rejected_latlon', 'rejected_speed', 'rejected_nonfinite'):
        assert values[key] == '0'


def test_all_groups_outside_is_a_warning_naming_the_parameters(tmp_path):
    flight = syn.Flight(duration=5.0)
    flight.write_tlog(str(tmp_path / 'f.tlog'))
    stamps = flight.group_stamps_ns()[:12]
    got = _run({'mavlink_url': str(tmp_path / 'f.tlog'), 'time_source': 'boot',
                'diagnostics_period_s': 0.1}, stamps,
               lambda g: len(g['status']) == len(stamps) and g['diag'] and 'none associated'
               in g['diag'][-1].status[0].message)
    assert {s.message for s in got['status']} == {'outside'}
    diag = got['diag'][-1].status[0]
    assert diag.level == DiagnosticStatus.WARN and '12 groups, none associated' in diag.message
    assert 'time_source' in diag.message and 'clock_mode' in diag.message


def test_missing_log_is_reported_not_fatal(tmp_path):
    missing = str(tmp_path / 'missing.tlog')
    got = _run({'mavlink_url': missing, 'diagnostics_period_s': 0.1}, [10**18, 10**18 + 1],
               lambda g: len(g['status']) == 2 and g['diag'])
    assert got['pose'] == []
    assert [s.message for s in got['status']] == ['no_clock', 'no_clock']
    diag = got['diag'][-1].status[0]
    assert diag.level == DiagnosticStatus.ERROR and missing in diag.message


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


@pytest.mark.parametrize('url', ['', 'udpin'])
def test_what_it_waits_for_is_logged_once(url, monkeypatch):
    """Without mavlink_url: one warning that there is no navigation source (WARN on /diagnostics, no
    error); a live link that sends nothing: one warning NAV_WAIT_S after start naming the URL, the
    parameter and the (resolved) group topic."""
    from openpano_ros.ros.nodes import nav_bridge
    monkeypatch.setattr(nav_bridge, 'NAV_WAIT_S', 0.3)
    mavlink_url = f'udpin:127.0.0.1:{_free_udp_port()}' if url else ''
    warnings = []

    def prepare(probe, spin):
        spin(1.0)  # past NAV_WAIT_S: the live link's report, if any, is due
    original = nav_bridge.NavBridge.get_logger

    def logger(self):
        log = original(self)
        log.warning = lambda text, *a, **k: warnings.append(text)
        return log
    monkeypatch.setattr(nav_bridge.NavBridge, 'get_logger', logger)
    got = _run({'mavlink_url': mavlink_url, 'diagnostics_period_s': 0.1}, [10**18], lambda g: len(g['diag']) >= 3,
               prepare=prepare)
    assert len(warnings) == 1, warnings
    if url:
        assert warnings[0] == (f'no MAVLink message on {mavlink_url} (mavlink_url) for 0.3 s; waiting for it and '
                               'for groups on /pano/group')
    else:
        assert warnings[0].startswith('no mavlink_url: no navigation source, the groups on /pano/group get no pose')
        diag = got['diag'][-1].status[0]
        assert diag.level == DiagnosticStatus.WARN and diag.message == 'no mavlink_url: no navigation source'


def test_live_udp_link(tmp_path):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(('127.0.0.1', 0))
    port = sock.getsockname()[1]
    sock.close()
    sender = mavutil.mavlink_connection(f'udpout:127.0.0.1:{port}', source_system=1)
    sent = []

    def done(got):  # keep feeding the link while spinning (udpin binds when the node starts)
        if len(sent) < 60:
            ms = 1000 + 20 * len(sent)
            sender.mav.attitude_quaternion_send(ms, 1, 0, 0, 0, 0, 0, 0)
            sender.mav.local_position_ned_send(ms, ms * 1e-3, 0, 0, 0, 0, 0)
            sender.mav.gps_raw_int_send(ms * 1000, 3, 473977000, 85456000, 500000, 0, 0, 0, 0, 9)
            sent.append(ms)
        return len(got['pose']) == 2

    try:
        stamps = [1_001_500_000_000, 1_001_610_000_000]
        got = _run({'mavlink_url': f'udpin:127.0.0.1:{port}', 'clock_mode': 'fixed',
                    'clock_b': 1000.0, 'wait_s': 30.0}, stamps, done)
    finally:
        sender.close()
    assert [_stamp(p) for p in got['pose']] == stamps
    # nose north in NED, x = north 1.5 m -> ENU y = 1.5, yaw +90 deg
    assert got['pose'][0].pose.position.y == pytest.approx(1.5, abs=1e-6)
    assert got['pose'][0].pose.orientation.z == pytest.approx(np.sqrt(0.5))


def test_live_udp_link_with_the_defaults_fits_the_receive_stamps():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(('127.0.0.1', 0))
    port = sock.getsockname()[1]
    sock.close()
    sender = mavutil.mavlink_connection(f'udpout:127.0.0.1:{port}', source_system=1)
    boot_origin = time.time() - 100.0  # the flight controller booted 100 s ago
    last = [0.0]

    def done(got):  # 50 Hz in real time; position north = boot seconds
        now = time.time()
        if now - last[0] >= 0.02:
            last[0] = now
            ms = int((now - boot_origin) * 1000)
            sender.mav.attitude_quaternion_send(ms, 1, 0, 0, 0, 0, 0, 0)
            sender.mav.local_position_ned_send(ms, ms * 1e-3, 0, 0, 0, 0, 0)
            sender.mav.gps_raw_int_send(ms * 1000, 3, 473977000, 85456000, 500000, 0, 0, 0, 0, 9)
        return len(got['pose']) == 2

    start = time.time()
    stamps = [int((start + dt) * 1e9) for dt in (4.0, 4.5)]  # on the node's (system) clock
    try:
        got = _run({'mavlink_url': f'udpin:127.0.0.1:{port}', 'fit_interval_s': 0.5,
                    'wait_s': 30.0}, stamps, done, deadline_s=30.0)
    finally:
        sender.close()
    assert [_stamp(p) for p in got['pose']] == stamps
    north = np.array([p.pose.position.y for p in got['pose']])
    assert np.abs(north - (np.array(stamps) * 1e-9 - boot_origin)).max() < 0.03  # poll latency


def test_fit_clock_from_image_clock_imu(tmp_path):
    flight = syn.Flight(duration=30.0)
    flight.write_tlog(str(tmp_path / 'f.tlog'))
    t_img, w_img = flight.image_gyro(rate=100.0)
    stamps = flight.group_stamps_ns()[100:500:40]

    def feed(probe, spin):
        pub = probe.create_publisher(Imu, '/cam_imu', 1000)
        for _ in range(100):
            if pub.get_subscription_count():
                break
            spin(0.05)
        for k, (t, w) in enumerate(zip(t_img, w_img)):
            msg = Imu()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(round(t * 1e9)), 10**9)
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = map(float, w)
            pub.publish(msg)
            if k % 250 == 249:  # the node keeps the last 1000 unread messages
                spin(0.3)

    got = _run({'mavlink_url': str(tmp_path / 'f.tlog'), 'clock_mode': 'fit',
                'imu_topic': '/cam_imu', 'fit_interval_s': 0.2, 'wait_s': 60.0,
                'diagnostics_period_s': 0.1},
               stamps, lambda g: len(g['pose']) == len(stamps), prepare=feed)
    assert [_stamp(p) for p in got['pose']] == stamps
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    pos = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                    for p in got['pose']])
    assert np.abs(pos - syn.position_enu(t_nav)).max() < 0.01
    diag = {kv.key: kv.value for kv in got['diag'][-1].status[0].values}
    assert diag['clock_mode'] == 'fit' and abs(float(diag['clock_b']) - flight.b) < 2e-3


def test_diagnostics_are_named_after_the_node(tmp_path):
    ctx = rclpy.Context()
    ctx.init()
    executor = SingleThreadedExecutor(context=ctx)
    node = probe = None
    names = []
    try:
        node = NavBridge(context=ctx, parameter_overrides=[Parameter('mavlink_url', value=str(tmp_path / 'x.tlog')),
                                                           Parameter('diagnostics_period_s', value=0.1)])
        probe = rclpy.create_node('diag_probe', context=ctx)
        probe.create_subscription(DiagnosticArray, '/diagnostics', lambda m: names.extend(s.name for s in m.status),
                                  QoSProfile(depth=100))
        executor.add_node(node)
        executor.add_node(probe)
        end = time.monotonic() + 30
        while not names and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        assert names and names[0] == '/nav_bridge: navigation'
    finally:
        for n in (probe, node):
            if n is not None:
                executor.remove_node(n)
                n.destroy_node()
        executor.shutdown()
        ctx.try_shutdown()
