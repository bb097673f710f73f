"""Navigation robustness: a plain drifting tlog with the defaults (issue 17 item 8), implausible
records and a flight-controller reboot (issue 18 item 9), counters and exit codes."""
import csv
import math
import re

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from support import nav_bag
from support import nav_synthetic as syn

from openpano_ros.cli.main import main
from openpano_ros.core.navigation.mavlink_logs import read_tlog
from openpano_ros.core.navigation.mavlink_records import NavCollector
from openpano_ros.core.navigation.pose_association import associate_groups
from openpano_ros.core.navigation.time_source import clock_from_options

CAMS = [f'/cam{i}/image_raw' for i in range(4)]
DRIFT_PPM = 35.0
OUTAGE = (30.0, 30.5)


def _plain_flight(**kw) -> syn.Flight:
    """Issue 17's log: 35 ppm drift, boot stamps, 1-6 ms latency, no SYSTEM_TIME, an outage and a
    truncated last record."""
    options = dict(a=1 + DRIFT_PPM * 1e-6, b=1_700_000_123.4567, latency=(0.001, 0.006),
                   system_time='none', outages=[OUTAGE], truncate=7, garbage=False)
    return syn.Flight(**{**options, **kw})


def _angle_deg(q1, q2):
    return math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q1, q2))))))


def _rows(path):
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def _expected(flight, t_nav, margin=0.02):
    lo, hi = flight.t0, flight.t0 + flight.duration - 0.05  # the truncated tail
    return ['outside' if t < lo or t > hi
            else 'gap' if OUTAGE[0] - margin < t < OUTAGE[1] + margin else 'ok' for t in t_nav]


def _check_ok(flight, t_nav, position, orientation):
    p_err = np.linalg.norm(np.asarray(position) - syn.position_enu(t_nav), axis=1)
    q_err = [_angle_deg(q, q_true) for q, q_true in zip(orientation, syn.attitude_enu(t_nav))]
    assert p_err.max() < 0.01 and max(q_err) < 0.1


@pytest.fixture(scope='module')
def plain(tmp_path_factory):
    root = tmp_path_factory.mktemp('plain')
    flight = _plain_flight()
    flight.write_tlog(str(root / 'flight.tlog'))
    inside = flight.group_stamps_ns(rate=10.0, margin=0.3)
    edges = [int(flight.image_time(t) * 1e9) for t in (flight.t0 - 1.0, flight.t0 + 41.0)]
    stamps = sorted([*inside, *edges])
    nav_bag.write_group_bag(str(root / 'bag'), stamps, CAMS)
    return flight, root, stamps


def test_plain_tlog_associates_with_the_defaults(plain, capsys):
    flight, root, stamps = plain
    rc = main(['associate', '--bag', str(root / 'bag'), '--mavlink', str(root / 'flight.tlog'),
               '--out', str(root / 'nav.csv')])
    out = capsys.readouterr().out
    assert rc == 0
    drift = float(re.search(r'clock host_envelope: a=\S+ \(([-+.\d]+) ppm\)', out).group(1))
    assert abs(drift - DRIFT_PPM) < 5.0
    assert 'truncated 1' in out and 'unknown 0' in out and 'skipped 0' in out
    rows = _rows(root / 'nav.csv')
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    status = [r['status'] for r in rows]
    assert status == _expected(flight, t_nav)
    assert status.count('gap') >= 4 and status.count('outside') == 2
    ok = [i for i, s in enumerate(status) if s == 'ok']
    _check_ok(flight, t_nav[ok], [[float(rows[i][k]) for k in ('px', 'py', 'pz')] for i in ok],
              [[float(rows[i][k]) for k in ('qx', 'qy', 'qz', 'qw')] for i in ok])


def test_a_boot_clock_that_misses_every_group_says_so_and_fails(plain, capsys):
    _, root, stamps = plain
    rc = main(['associate', '--bag', str(root / 'bag'), '--mavlink', str(root / 'flight.tlog'),
               '--out', str(root / 'boot.csv'), '--time-source', 'boot'])
    captured = capsys.readouterr()
    assert rc == 1
    [line] = [x for x in captured.err.splitlines() if 'no group associated' in x]
    assert f'all {len(stamps)} groups' in line and 'outside' in line
    assert '--time-source' in line and '--clock' in line
    assert {r['status'] for r in _rows(root / 'boot.csv')} == {'outside'}


def test_system_time_is_used_when_consistent(tmp_path):
    flight = _plain_flight(system_time='image', latency=(0.02, 0.05))
    flight.write_tlog(str(tmp_path / 'f.tlog'))
    clocks = clock_from_options(read_tlog(str(tmp_path / 'f.tlog')))
    [cmap] = clocks.maps
    assert cmap.mode == 'system_time' and abs(cmap.b - flight.b) < 1e-3  # no 20 ms latency
    unrelated = _plain_flight(system_time='unrelated')
    unrelated.write_tlog(str(tmp_path / 'u.tlog'))
    clocks = clock_from_options(read_tlog(str(tmp_path / 'u.tlog')))
    assert clocks.maps[0].mode == 'host_envelope' and 'SYSTEM_TIME not used' in clocks.notes[0]
    assert abs(clocks.maps[0].drift_ppm - DRIFT_PPM) < 5.0


def _replace(messages, kind, every, make):
    """Replace every ``every``-th message of ``kind`` by ``make(t, msg)``; return how many."""
    count, out = 0, []
    for t, msg in messages:
        if msg.get_type() == kind:
            count += 1
            if count % every == 0:
                msg = make(t, msg)
        out.append((t, msg))
    return out, sum(1 for _, m in messages if m.get_type() == kind) // every


MAV = mavlink.MAVLink(None)


@pytest.mark.parametrize('kind, reason, make', [
    ('LOCAL_POSITION_NED', 'position',
     lambda t, m: MAV.local_position_ned_encode(m.time_boot_ms, 1e30, m.y, m.z, 0, 0, 0)),
    ('LOCAL_POSITION_NED', 'speed',
     lambda t, m: MAV.local_position_ned_encode(m.time_boot_ms, m.x + 50.0, m.y, m.z, 0, 0, 0)),
    ('ATTITUDE_QUATERNION', 'quaternion',  # 100 deg off, renormalised it would pass
     lambda t, m: MAV.attitude_quaternion_encode(m.time_boot_ms, 0.7, 0.9, 0.0, 0.1, 0, 0, 0)),
    ('ATTITUDE_QUATERNION', 'nonfinite',
     lambda t, m: MAV.attitude_quaternion_encode(m.time_boot_ms, math.nan, 0, 0, 0, 0, 0, 0)),
    ('GPS_RAW_INT', 'latlon',  # INT32_MAX: 214.7483647 deg
     lambda t, m: MAV.gps_raw_int_encode(m.time_usec, 3, 2**31 - 1, m.lon, m.alt, 90, 120, 0, 0,
                                         12, 0, 800, 1200)),
])
def test_implausible_records_are_rejected_and_counted(tmp_path, kind, reason, make):
    flight = _plain_flight(outages=[], truncate=0)
    messages, n_bad = _replace(flight.messages(), kind, 7, make)
    flight.write_tlog(str(tmp_path / 'f.tlog'), messages)
    rec = read_tlog(str(tmp_path / 'f.tlog'))
    counters = rec.stats.as_dict()
    assert counters[f'rejected_{reason}'] == n_bad > 10
    assert sum(v for k, v in counters.items() if k.startswith('rejected_')) == n_bad
    stamps = flight.group_stamps_ns(rate=10.0)
    nav = associate_groups(stamps, rec, clock_from_options(rec))
    assert [g.status for g in nav] == ['ok'] * len(stamps)
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    _check_ok(flight, t_nav, [g.position for g in nav], [g.orientation for g in nav])
    if reason == 'latlon':
        lat = np.array([g.gnss['lat'] for g in nav])
        assert {g.fix_status for g in nav} == {'ok'} and np.abs(lat - syn.LAT0).max() < 1e-3


def _reboot_flights():
    """Two boot sessions: boot 20-40 s, a 3 s reboot, then boot 5-25 s again (overlapping)."""
    first = _plain_flight(duration=20.0, outages=[], truncate=0)
    second = _plain_flight(t0=5.0, duration=20.0, outages=[], truncate=0, seed=11)
    second.b = first.image_time(first.t0 + first.duration) + 3.0 - second.a * second.t0
    return first, second


def test_reboot_splits_the_streams(tmp_path, capsys):
    first, second = _reboot_flights()
    (tmp_path / 'f.tlog').write_bytes(first.tlog_bytes() + second.tlog_bytes())
    stamps = [*first.group_stamps_ns(rate=10.0), *second.group_stamps_ns(rate=10.0)]
    in_reboot = [int((first.image_time(40.0) + dt) * 1e9) for dt in (0.5, 1.5, 2.5)]
    rec = read_tlog(str(tmp_path / 'f.tlog'))
    assert rec.stats.reboots == 1 and rec.sessions == 2
    clocks = clock_from_options(rec)
    assert [m.mode for m in clocks.maps] == ['host_envelope'] * 2
    assert all(abs(m.drift_ppm - DRIFT_PPM) < 5.0 for m in clocks.maps)
    nav = associate_groups(sorted([*stamps, *in_reboot]), rec, clocks)
    by_stamp = {g.stamp_ns: g for g in nav}
    assert [by_stamp[s].status for s in in_reboot] == ['reboot'] * 3
    for flight, part in ((first, first.group_stamps_ns(rate=10.0)),
                         (second, second.group_stamps_ns(rate=10.0))):
        assert {by_stamp[s].status for s in part} == {'ok'}
        _check_ok(flight, flight.nav_time(np.array(part) * 1e-9),
                  [by_stamp[s].position for s in part], [by_stamp[s].orientation for s in part])
    # one fixed map for both sessions (the first one's): the overlap is ambiguous, never `ok`
    nav_bag.write_group_bag(str(tmp_path / 'bag'), stamps, CAMS)
    rc = main(['associate', '--bag', str(tmp_path / 'bag'), '--mavlink', str(tmp_path / 'f.tlog'),
               '--out', str(tmp_path / 'fixed.csv'), '--clock', 'fixed', '--clock-a',
               repr(first.a), '--clock-b', repr(first.b)])
    assert rc == 0 and 'reboots 1' in capsys.readouterr().out
    rows = {int(r['group_stamp_ns']): r for r in _rows(tmp_path / 'fixed.csv')}
    t_first = first.nav_time(np.array(first.group_stamps_ns(rate=10.0)) * 1e-9)
    for s, t in zip(first.group_stamps_ns(rate=10.0), t_first):
        assert rows[s]['status'] == ('reboot' if t < 24.995 else 'ok')  # second session: 5.01-24.99 s
        if rows[s]['status'] == 'ok':
            p = np.array([float(rows[s][k]) for k in ('px', 'py', 'pz')])
            assert np.linalg.norm(p - syn.position_enu(t)) < 0.01


def test_reboot_detection_is_per_sender():
    mav1, mav2 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1), mavlink.MAVLink(None, 1, 154)
    c = NavCollector()
    for k in range(5):  # a gimbal with its own, younger boot clock interleaved: no reboot
        for mav, ms in ((mav1, 60_000 + 20 * k), (mav2, 3_000 + 20 * k)):
            msg = mav.attitude_quaternion_encode(ms, 1, 0, 0, 0, 0, 0, 0)
            c.add(mavlink.MAVLink(None).decode(bytearray(msg.pack(mav))), 0.0)
    assert c.records().sessions == 1 and c.stats.reboots == 0
    c.add(mavlink.MAVLink(None).decode(bytearray(
        mav1.attitude_quaternion_encode(1_000, 1, 0, 0, 0, 0, 0, 0).pack(mav1))), 0.0)
    rec = c.records()
    assert rec.sessions == 2 and c.stats.reboots == 1
    assert rec.attitude.session.tolist().count(1) == 1


def _shifted_local_positions(messages, shifted, offset_north_m):
    """LOCAL_POSITION_NED moved `offset_north_m` north where `shifted(t)`; returns (messages, count)."""
    out, count = [], 0
    for t, msg in messages:
        if msg.get_type() == 'LOCAL_POSITION_NED' and shifted(t):
            msg = MAV.local_position_ned_encode(msg.time_boot_ms, msg.x + offset_north_m, msg.y, msg.z, 0, 0, 0)
            count += 1
        out.append((t, msg))
    return out, count


def test_short_position_spikes_are_rejected_not_taken_as_the_new_track(tmp_path):
    """Issue 33 defect 15: 1 km jumps for 100 ms every 0.7 s were associated `ok` (each spike's 5
    consistent records made it "the new track"); a multicopter needs 34 s to get 1 km away."""
    flight = _plain_flight(outages=[], truncate=0)
    messages, n_spiked = _shifted_local_positions(flight.messages(), lambda t: (t - flight.t0) % 0.7 > 0.6, 1000.0)
    flight.write_tlog(str(tmp_path / 'f.tlog'), messages)
    rec = read_tlog(str(tmp_path / 'f.tlog'))
    assert rec.stats.as_dict()['rejected_speed'] == n_spiked > 250
    stamps = flight.group_stamps_ns(rate=10.0)
    nav = associate_groups(stamps, rec, clock_from_options(rec))
    assert [g.status for g in nav] == ['ok'] * len(stamps)
    _check_ok(flight, flight.nav_time(np.array(stamps) * 1e-9), [g.position for g in nav],
              [g.orientation for g in nav])


def test_a_lasting_jump_becomes_the_new_track_after_its_reach_time(tmp_path, capsys):
    """An EKF reset that moves the track 20 m for good: held 1.4 s (20 m from rest at 20 m/s^2),
    then taken with its held records; with --max-accel 0.5 it would take 9 s and stays rejected
    for the rest of the log."""
    flight = _plain_flight(outages=[], truncate=0)
    jump_at = flight.t0 + 20.0
    messages, n_shifted = _shifted_local_positions(flight.messages(), lambda t: t >= jump_at, 20.0)
    flight.write_tlog(str(tmp_path / 'f.tlog'), messages)
    rec = read_tlog(str(tmp_path / 'f.tlog'))
    assert rec.stats.as_dict()['rejected_speed'] == 0 and n_shifted > 900
    stamps = flight.group_stamps_ns(rate=10.0)
    nav = associate_groups(stamps, rec, clock_from_options(rec))
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    expected = syn.position_enu(t_nav) + np.where(t_nav[:, None] >= jump_at + 0.02, [0.0, 20.0, 0.0], 0.0)
    settled = np.abs(t_nav - jump_at) > 0.05  # the group between the last old and first new record
    assert {g.status for g in nav} == {'ok'}
    assert np.abs(np.array([g.position for g in nav]) - expected)[settled].max() < 0.01
    # the options reach the reader: associate --max-accel 0.5 holds the jump for 9 s, then takes it
    nav_bag.write_group_bag(str(tmp_path / 'bag'), stamps, CAMS)
    assert main(['associate', '--bag', str(tmp_path / 'bag'), '--mavlink', str(tmp_path / 'f.tlog'),
                 '--out', str(tmp_path / 'nav.csv'), '--max-accel', '0.5']) == 0
    assert 'rejected_speed 0' in capsys.readouterr().out  # held, then taken: not rejected in the end
    assert main(['associate', '--bag', str(tmp_path / 'bag'), '--mavlink', str(tmp_path / 'f.tlog'),
                 '--out', str(tmp_path / 'nav.csv'), '--max-accel', '0.05']) == 0
    out = capsys.readouterr().out
    rejected = int(re.search(r'rejected_speed (\d+)', out).group(1))
    assert rejected == n_shifted  # 20 m from rest at 0.05 m/s^2 takes 28 s: past the end of the log
    status = [r['status'] for r in _rows(tmp_path / 'nav.csv')]
    assert status.count('ok') < len(stamps) // 2 + 5


@pytest.mark.parametrize('duration', [1.0, 1.5])
def test_a_short_tlog_gets_an_offset_only_clock_map(tmp_path, duration):
    """Issue 33 defect 16: 1 s of 50 Hz records (host stamps 1-6 ms late) failed with 'only 1
    host-stamp anchors (need 3)'; an offset is enough for a short log, the drift held at zero."""
    flight = _plain_flight(duration=duration, outages=[], truncate=0)
    flight.write_tlog(str(tmp_path / 'short.tlog'))
    rec = read_tlog(str(tmp_path / 'short.tlog'))
    clocks = clock_from_options(rec)
    [cmap] = clocks.maps
    assert cmap.mode == 'host_offset' and cmap.a == 1.0 and cmap.anchors in (1, 2)
    # the least latency (>= 1 ms) and 35 ppm of drift over 20 s of boot time (0.7 ms) stay in b
    lag = cmap.b - (flight.image_time(flight.t0) - flight.t0)
    assert 0.001 <= lag < 0.003
    assert clocks.notes == (f'host stamps: offset only, drift held at zero ({cmap.anchors} of the 3 one-second '
                            'windows a drift fit needs)',)
    stamps = flight.group_stamps_ns(rate=20.0, margin=0.1)
    nav = associate_groups(stamps, rec, clocks)
    assert [g.status for g in nav] == ['ok'] * len(stamps) and len(stamps) >= 16
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    _check_ok(flight, t_nav, [g.position for g in nav], [g.orientation for g in nav])
