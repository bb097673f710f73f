"""MAVLink readers: frame conversions, tlog framing with bad bytes, DataFlash, a live UDP link."""
import math
import struct
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from support import nav_synthetic as syn

from openpano_ros.core.navigation.enu_frames import euler_to_quat, frd_to_flu, ned_frd_to_enu_flu, ned_to_enu
from openpano_ros.core.navigation.mavlink_logs import LiveReader, iter_tlog, read_dataflash, read_log, read_tlog
from openpano_ros.core.navigation.mavlink_records import NavCollector, ReadStats


def _yaw(q):
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def test_frame_conversions():
    # nose north, level, in NED -> FLU in ENU faces +y: yaw +90 deg
    q = ned_frd_to_enu_flu(np.array([0.0, 0.0, 0.0, 1.0]))
    assert _yaw(q) == pytest.approx(math.pi / 2)
    # nose east -> identity in ENU
    np.testing.assert_allclose(ned_frd_to_enu_flu(euler_to_quat(0, 0, math.pi / 2)),
                               [0, 0, 0, 1], atol=1e-12)
    # right wing down (FRD roll +) is a positive FLU roll about the forward axis
    q = ned_frd_to_enu_flu(euler_to_quat(0.3, 0, math.pi / 2))
    np.testing.assert_allclose(q, [math.sin(0.15), 0, 0, math.cos(0.15)], atol=1e-12)
    assert ned_to_enu(1.0, 2.0, -3.0) == (2.0, 1.0, 3.0)
    assert frd_to_flu(1.0, 2.0, 3.0) == (1.0, -2.0, -3.0)


@pytest.fixture(scope='module')
def flight_tlog(tmp_path_factory):
    flight = syn.Flight(no_fix=[(40.0, 42.0)])
    path = str(tmp_path_factory.mktemp('tlog') / 'flight.tlog')
    flight.write_tlog(path)
    return flight, path


def test_tlog_records_and_garbage(flight_tlog):
    flight, path = flight_tlog
    rec = read_tlog(path)
    written = {}
    for _, msg in flight.messages():
        written[msg.get_type()] = written.get(msg.get_type(), 0) + 1
    assert {k[4:]: v for k, v in rec.stats.as_dict().items() if k.startswith('msg_')} == written
    assert rec.stats.garbage_bytes == flight.written['garbage_bytes'] > 0
    assert rec.stats.crc_errors == rec.stats.truncated == 0
    # stamps are the boot time fields, values in ENU / FLU
    assert rec.attitude.t[0] == pytest.approx(flight.t0)
    np.testing.assert_allclose(rec.position.values, syn.position_enu(rec.position.t), atol=1e-5)
    true_q = syn.attitude_enu(rec.attitude.t[::50])
    dots = np.abs(np.sum(rec.attitude.values[::50] * true_q, axis=1))
    assert dots.min() > 1 - 1e-12
    assert rec.gyro_source == 'SCALED_IMU'
    np.testing.assert_allclose(rec.gyro.values[:, 1], -flight.gyro(rec.gyro.t)[:, 1], atol=6e-4)
    lat, lon, alt, fix, sats, h_acc, v_acc = rec.gnss.values[0]
    assert (fix, sats, h_acc, v_acc) == (3, 12, pytest.approx(0.8), pytest.approx(1.2))
    assert lat == pytest.approx(syn.LAT0 + math.degrees(syn.position_enu(flight.t0)[1]
                                                         / syn.EARTH_R), abs=2e-7)


def test_tlog_host_time_source(flight_tlog):
    flight, path = flight_tlog
    rec = read_tlog(path, time_source='host')
    lag = rec.attitude.t - flight.image_time(read_tlog(path).attitude.t)
    assert lag.min() >= 0 and lag.max() <= 0.03


def _frame(mav, msg, host=1_700_000_000.0):
    return struct.pack('>Q', int(host * 1e6)) + msg.pack(mav)


def test_crc_error_and_truncated_frame_are_counted():
    mav = mavlink.MAVLink(None)
    good = [_frame(mav, mav.attitude_quaternion_encode(1000 + 20 * k, 1, 0, 0, 0, 0, 0, 0))
            for k in range(4)]
    bad = bytearray(good[1])
    bad[20] ^= 0xFF  # payload byte: CRC fails
    data = good[0] + bytes(bad) + b'\x00\xfd\x07junk' + good[2] + good[3][:-5]
    stats = ReadStats()
    msgs = [m for _, m in iter_tlog(data, stats)]
    assert [m.time_boot_ms for m in msgs] == [1000, 1040]
    assert stats.crc_errors >= 1 and stats.truncated == 1 and stats.garbage_bytes > 0


def test_gps_unix_time_uses_system_time():
    mav = mavlink.MAVLink(None)
    c = NavCollector()
    unix0 = 1_700_000_000_000_000
    gps = mav.gps_raw_int_encode(unix0 + 5_000_000, 3, 0, 0, 0, 0, 0, 0, 0, 9)
    c.add(gps, 0.0)  # no SYSTEM_TIME yet: skipped
    c.add(mav.system_time_encode(unix0 + 2_000_000, 12_000), 0.0)
    c.add(gps, 0.0)
    rec = c.records()
    assert rec.stats.skipped == 1
    assert rec.gnss.t.tolist() == [pytest.approx(15.0)]
    assert math.isnan(rec.gnss.values[0, 5])  # h_acc not reported


def test_attitude_euler_fallback_and_global_position():
    mav = mavlink.MAVLink(None)
    c = NavCollector()
    c.add(mav.attitude_encode(100, 0.0, 0.0, math.pi / 2, 0, 0, 0), 0.0)
    c.add(mav.global_position_int_encode(100, 473977000, 85456000, 500000, 0, 0, 0, 0, 0), 0.0)
    c.add(mav.global_position_int_encode(200, 473977000 + 90, 85456000, 501000, 0, 0, 0, 0, 0),
          0.0)
    rec = c.records()
    np.testing.assert_allclose(rec.attitude.values[0], [0, 0, 0, 1], atol=1e-12)
    assert rec.position_source == 'GLOBAL_POSITION_INT'
    np.testing.assert_allclose(rec.position.values[1], [0, 1.0019, 1.0], atol=1e-3)


def test_missing_log_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match='nope.tlog'):
        read_log(str(tmp_path / 'nope.tlog'))


def _df_fmt(type_id: int, name: str, fmt: str, cols: str) -> bytes:
    length = 3 + struct.calcsize('<' + ''.join({'Q': 'Q', 'f': 'f', 'B': 'B', 'L': 'i'}[c]
                                                for c in fmt))
    return struct.pack('<BBBBB4s16s64s', 0xA3, 0x95, 0x80, type_id, length, name.encode(),
                       fmt.encode(), cols.encode())


def test_dataflash_bin(tmp_path):
    path = tmp_path / 'flight.bin'
    data = [_df_fmt(130, 'ATT', 'Qfff', 'TimeUS,Roll,Pitch,Yaw'),
            _df_fmt(131, 'XKF1', 'Qfff', 'TimeUS,PN,PE,PD'),
            _df_fmt(132, 'GPS', 'QBBLLf', 'TimeUS,Status,NSats,Lat,Lng,Alt'),
            _df_fmt(133, 'IMU', 'Qfff', 'TimeUS,GyrX,GyrY,GyrZ')]
    for k in range(10):
        us = 1_000_000 + 100_000 * k
        data.append(struct.pack('<BBBQfff', 0xA3, 0x95, 130, us, 0.0, 0.0, 90.0))
        data.append(struct.pack('<BBBQfff', 0xA3, 0x95, 131, us, 1.0 * k, 2.0, -3.0))
        data.append(struct.pack('<BBBQBBiif', 0xA3, 0x95, 132, us, 3, 10, 473977000, 85456000,
                                500.0))
        data.append(struct.pack('<BBBQfff', 0xA3, 0x95, 133, us, 0.1, 0.2, 0.3))
    path.write_bytes(b''.join(data))
    rec = read_dataflash(str(path))
    assert len(rec.attitude) == len(rec.position) == len(rec.gnss) == len(rec.gyro) == 10
    assert rec.attitude.t[0] == pytest.approx(1.0)
    np.testing.assert_allclose(rec.attitude.values[0], [0, 0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(rec.position.values[3], [2.0, 3.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(rec.gnss.values[0, :5], [47.3977, 8.5456, 500.0, 3, 10])
    np.testing.assert_allclose(rec.gyro.values[0], [0.1, -0.2, -0.3], atol=1e-6)


def test_live_udp_link_skips_garbage():
    sock = __import__('socket').socket(2, 2)  # find a free localhost port
    sock.bind(('127.0.0.1', 0))
    port = sock.getsockname()[1]
    sock.close()
    reader = LiveReader(f'udpin:127.0.0.1:{port}')
    sender = mavutil.mavlink_connection(f'udpout:127.0.0.1:{port}', source_system=1)
    try:
        for k in range(5):
            sender.mav.attitude_quaternion_send(1000 + 20 * k, 1, 0, 0, 0, 0, 0, 0)
            sender.write(b'garbage!')  # a datagram of junk
        got = 0
        for _ in range(200):
            got += reader.poll()
            if len(reader.collector.records().attitude) == 5:
                break
            time.sleep(0.01)
        rec = reader.collector.records()
        np.testing.assert_allclose(rec.attitude.t, [1.0, 1.02, 1.04, 1.06, 1.08])
        assert rec.stats.garbage_bytes + rec.stats.crc_errors > 0
    finally:
        sender.close()
        reader.close()


def test_position_jumps_speed_checked_and_a_lasting_jump_becomes_the_track():
    mav = mavlink.MAVLink(None)
    c = NavCollector()
    # 20 ms apart: a spike, a 2 km jump held 60 ms (a multicopter needs 67 s), back, then a 3 m
    # jump held 0.8 s (it needs 0.55 s from rest at 20 m/s^2): the new track with its held records
    north = [0.0, 0.02, 0.04, 500.0, 0.08, 0.1, 2000.0, 2000.02, 2000.04, 2000.06, 0.2,
             *(3.22 + 0.02 * k for k in range(40))]
    for k, x in enumerate(north):
        c.add(mav.local_position_ned_encode(1000 + 20 * k, x, 0, 0, 0, 0, 0), 0.0)
    rec = c.records()
    assert rec.stats.rejected['speed'] == 5  # the spike and the short jump
    np.testing.assert_allclose(rec.position.values[:, 1], [x for x in north if x < 400],
                               atol=1e-3)
