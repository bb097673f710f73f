"""Pose association: SLERP edge cases, interval and gap rules, GNSS fix, the synthetic flight."""
import math

import numpy as np
import pytest
from support import nav_synthetic as syn

from openpano_ros.core.navigation.clock_map import ClockMap, fit_gyro_clock
from openpano_ros.core.navigation.mavlink_logs import read_tlog
from openpano_ros.core.navigation.mavlink_records import NavRecords, ReadStats, Series
from openpano_ros.core.navigation.pose_association import associate_groups, bracket, slerp


def _qz(angle):
    return np.array([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)])


def _angle_deg(q0, q1):
    return math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q0, q1))))))


def test_slerp_matches_rotation_and_takes_shortest_arc():
    np.testing.assert_allclose(slerp(_qz(0.0), _qz(1.0), 0.25), _qz(0.25), atol=1e-12)
    # q and -q are the same rotation: the antipodal sign must not send it the long way round
    q = slerp(_qz(0.0), -_qz(math.pi / 2), 0.5)
    assert _angle_deg(q, _qz(math.pi / 4)) < 1e-9
    q = slerp(_qz(3.0), _qz(-3.0), 0.5)  # across +-pi: midpoint at pi, not at 0
    assert _angle_deg(q, _qz(math.pi)) < 1e-9


def test_slerp_small_angle_limit_is_normalised_lerp():
    q0 = _qz(0.3)
    q1 = q0 + np.array([0.0, 0.0, 1e-13, 0.0])
    q = slerp(q0, q1 / np.linalg.norm(q1), 0.5)
    assert np.isfinite(q).all() and np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(q, q0, atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q0, np.array([0.0, 0.7, 1.0])), [q0] * 3, atol=1e-15)


def test_gap_rule_and_recorded_interval():
    br = bracket(np.array([0.0, 0.1, 0.35, 0.5]), np.array([0.2, 0.05, 0.5]), 0.2)
    assert list(br.status) == ['gap', 'ok', 'ok']  # 0.25 s gap rejected
    assert br.lam[1] == pytest.approx(0.5) and br.lam[2] == pytest.approx(1.0)
    br = bracket(np.array([0.0, 0.1, 0.25]), np.array([0.2]), 0.2)
    assert list(br.status) == ['ok'] and br.lam[0] == pytest.approx(2 / 3)  # 0.15 s accepted
    br = bracket(np.array([1.0, 2.0]), np.array([0.5, 2.5]), 0.2)
    assert list(br.status) == ['outside', 'outside']
    assert (br.prev.tolist(), br.next.tolist()) == ([-1, 1], [0, -1])
    assert list(bracket(np.zeros(0), np.array([1.0]), 0.2).status) == ['outside']


def _records(att_t, att_q, pos_t, pos_p, gnss_t=(), gnss=()):
    return NavRecords(Series(np.array(att_t, float), np.array(att_q, float).reshape(-1, 4)),
                      Series(np.array(pos_t, float), np.array(pos_p, float).reshape(-1, 3)),
                      Series(np.array(gnss_t, float), np.array(gnss, float).reshape(-1, 7)),
                      Series(np.zeros(0), np.zeros((0, 3))), '', 'LOCAL_POSITION_NED',
                      np.zeros((0, 2), np.int64), ReadStats())


def test_associate_groups_statuses_and_stamps():
    fix = [47.0, 8.0, 500.0, 3, 10, 0.5, 0.9]
    rec = _records([1.0, 1.1], [_qz(0.0), _qz(0.2)], [1.0, 1.1], [[0, 0, 0], [1, 2, 3]],
                   [1.0, 1.1, 1.2], [fix, [47.001, 8.0, 510.0, 3, 11, 0.6, 1.0],
                                     [0, 0, 0, 0, 0, 0, 0]])
    clock = ClockMap(a=1.0, b=100.0, mode='fixed')
    stamps = [int(101.025e9), int(100.5e9), int(101.5e9), int(101.15e9)]
    g, before, after, no_fix = associate_groups(stamps, rec, clock)
    assert g.status == 'ok' and g.stamp_ns == stamps[0]
    np.testing.assert_allclose(g.position, [0.25, 0.5, 0.75])
    assert _angle_deg(g.orientation, _qz(0.05)) < 1e-9
    assert (g.nav_stamp_prev_ns, g.nav_stamp_next_ns) == (1_000_000_000, 1_100_000_000)
    assert g.fix_status == 'ok' and g.gnss['lat'] == pytest.approx(47.00025)
    assert g.gnss['alt'] == pytest.approx(502.5) and g.gnss['satellites'] == 10
    assert before.status == 'outside' and before.nav_stamp_prev_ns is None
    assert before.nav_stamp_next_ns == 1_000_000_000 and math.isnan(before.position[0])
    assert after.status == 'outside' and after.nav_stamp_prev_ns == 1_100_000_000
    assert no_fix.status == 'outside' and no_fix.fix_status == 'no_fix'
    assert [n.status for n in associate_groups(stamps, rec, None)] == ['no_clock'] * 4
    only_att = _records([1.0, 1.1], [_qz(0.0), _qz(0.2)], [], [])
    g = associate_groups(stamps[:1], only_att, clock)[0]
    assert g.status == 'outside' and g.fix_status == 'outside'


def test_synthetic_flight_poses_within_1cm_and_0p1deg(tmp_path):
    flight = syn.Flight(gaps=[(30.0, 30.25), (35.0, 35.1)], no_fix=[(40.0, 42.0)])
    flight.write_tlog(str(tmp_path / 'f.tlog'))
    rec = read_tlog(str(tmp_path / 'f.tlog'))
    clock = fit_gyro_clock(rec.gyro.t, rec.gyro.values, *flight.image_gyro())
    edge = [int(flight.image_time(t) * 1e9) for t in (flight.t0 - 1.0, flight.t0 + 41.0)]
    stamps = flight.group_stamps_ns() + edge
    nav = associate_groups(stamps, rec, clock)
    t_nav = flight.nav_time(np.array(stamps) * 1e-9)
    status = np.array([n.status for n in nav])
    in_gap = (t_nav > 29.98) & (t_nav < 30.27)  # records 0.28 s apart around the first hole
    assert (status[in_gap] == 'gap').all() and in_gap.sum() >= 5
    assert list(status[-2:]) == ['outside', 'outside']
    ok = status == 'ok'
    assert ok.sum() == len(stamps) - in_gap.sum() - 2  # the 0.14 s hole is accepted
    p_err = np.linalg.norm(np.array([n.position for n in nav])[ok] - syn.position_enu(t_nav[ok]),
                           axis=1)
    q_err = [_angle_deg(n.orientation, q)
             for n, q in zip(np.array(nav)[ok], syn.attitude_enu(t_nav[ok]))]
    assert p_err.max() < 0.01 and max(q_err) < 0.1
    fix = np.array([n.fix_status for n in nav])
    no_fix = (t_nav > 39.9) & (t_nav < 42.1)
    assert (fix[no_fix] == 'no_fix').all() and (fix[ok & ~no_fix] == 'ok').all()
