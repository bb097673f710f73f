"""Flight-controller and GNSS records from MAVLink links and logs, in ROS conventions (ROS-free).

Sources (core.navigation.mavlink_logs): live links, ``.tlog`` telemetry logs and ArduPilot
DataFlash ``.bin`` logs, each feeding a :class:`NavCollector`. This module is longer than most
(~470 lines) because the collector's one handler per message kind and the plausibility checks
belong with the records they fill.

Messages: ATTITUDE_QUATERNION (preferred over ATTITUDE), LOCAL_POSITION_NED (GLOBAL_POSITION_INT
in a local tangent plane about its first sample when no local position exists), GPS_RAW_INT
(fix type, satellites, accuracies), SCALED_IMU / RAW_IMU / HIGHRES_IMU gyroscope, SYSTEM_TIME and
TIMESYNC.

Time: a record's navigation stamp ``t`` (seconds) is the message's own flight-controller boot time
(``time_boot_ms`` / ``time_usec``), because tlog host stamps carry transport jitter. A ``time_usec``
that is a UNIX time (GPS_RAW_INT on some autopilots) is brought to boot time with the latest
SYSTEM_TIME pair, and skipped while none has been seen. With ``time_source='host'`` every record
uses the host stamp instead (tlog stamp, or the receive time of a live link); the host stamp is
also the fallback for a message without a time field. ``'auto'`` stamps like ``'boot'``; for every
time source the collector keeps what maps boot time to the host clock: per boot session and
second of boot time the record with the smallest host-minus-boot difference (the lower envelope,
where the link latency is least) and the SYSTEM_TIME pairs (boot, UNIX).

Boot sessions: a boot stamp more than 1 s behind the latest one of the same sender (system,
component) is a flight-controller reboot; it starts a new session. Every sample carries its
session, and nothing is interpolated across sessions.

Plausibility: records with a non-finite value, a position beyond 1e5 m, a quaternion whose norm
is off by more than 1 %, a latitude/longitude out of range, or a position (local, global, GNSS
with a fix) implying more than ``max_speed_m_s`` from the previous record of its stream are
rejected and counted by reason. A jump (an EKF reset, a new GNSS solution) becomes the new track
once at least 3 mutually plausible records have held it for as long as the vehicle would need to
cover the jump from rest at ``max_accel_m_s2`` and ``max_speed_m_s`` (:class:`Plausibility`); a
spike that returns to the track sooner stays rejected. The defaults are a multicopter's.

Frames (core.navigation.enu_frames): MAVLink uses a local NED world frame and an FRD
(forward-right-down) body frame; records are converted to ROS REP 103: positions ENU
``(x, y, z) = (east, north, up) = (y_ned, x_ned, -z_ned)``, attitude as the FLU (forward-left-up)
body orientation in ENU,
``q_enu_flu = q_enu_ned * q_ned_frd * q_frd_flu``, quaternions ``(x, y, z, w)``; gyroscope rates
in FLU ``(p, -q, -r)`` rad/s (RAW_IMU taken as mrad/s, the ArduPilot convention).

Garbage bytes, truncated frames, CRC failures and unknown messages are skipped and counted in
:class:`ReadStats`; they never raise.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from openpano_ros.core.navigation.enu_frames import euler_to_quat, frd_to_flu, ned_frd_to_enu_flu, ned_to_enu

_UNIX_USEC_MIN = 10**15  # time_usec above this (~31.7 years) is a UNIX time, not a boot time
_EARTH_RADIUS_M = 6378137.0
TIME_SOURCES = ('auto', 'boot', 'host')
ENVELOPE_WINDOW_S = 1.0  # boot-time window of one lower-envelope point
REBOOT_BACKSTEP_S = 1.0  # a boot stamp this far behind the sender's latest one is a reboot
MAX_POSITION_M = 1e5
MAX_QUAT_NORM_ERROR = 0.01
_JUMP_CONFIRM = 3  # consistent records after a jump that make it the new track, at least
REJECT_REASONS = ('nonfinite', 'position', 'quaternion', 'latlon', 'speed')


@dataclass(frozen=True)
class Plausibility:
    """Motion bounds of the vehicle. Multicopter defaults: 30 m/s is above the top speed of camera
    multicopters (23 m/s for a DJI Matrice 300); 20 m/s^2 is about 2 g, twice the horizontal 1 g of
    the 45 degree tilt flight controllers hold by default (ArduPilot ANGLE_MAX, PX4 MPC_TILTMAX_AIR).
    A fixed-wing or a car needs its own values."""

    max_speed_m_s: float = 30.0
    max_accel_m_s2: float = 20.0

    def __post_init__(self) -> None:
        for name in ('max_speed_m_s', 'max_accel_m_s2'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be a finite number > 0, got {value!r}')

    def reach_time_s(self, distance_m: float) -> float:
        """Least time to cover `distance_m` from rest, accelerating at most max_accel_m_s2 up to
        max_speed_m_s."""
        v, a = self.max_speed_m_s, self.max_accel_m_s2
        if distance_m <= v * v / (2 * a):
            return math.sqrt(2 * distance_m / a)
        return distance_m / v + v / (2 * a)


@dataclass
class ReadStats:
    """Counters of what a reader saw; nothing here is fatal."""

    messages: int = 0
    garbage_bytes: int = 0
    crc_errors: int = 0
    truncated: int = 0
    unknown: int = 0
    skipped: int = 0
    reboots: int = 0
    rejected: Counter = field(default_factory=Counter)  # implausible records by reason
    by_type: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict[str, int]:
        """Flat counters: ``rejected_<reason>`` for every reason, per-type counts as ``msg_<type>``."""
        out = {k: getattr(self, k) for k in ('messages', 'garbage_bytes', 'crc_errors',
                                              'truncated', 'unknown', 'skipped', 'reboots')}
        out.update({f'rejected_{k}': self.rejected[k] for k in REJECT_REASONS})
        out.update({f'msg_{k}': v for k, v in sorted(self.by_type.items())})
        return out

    def summary(self) -> str:
        """Every counter but the per-type ones, ``name value`` comma-separated."""
        return ', '.join(f'{k} {v}' for k, v in self.as_dict().items() if not k.startswith('msg_'))


@dataclass(frozen=True)
class Series:
    """Samples sorted by (session, t): ``t`` (N,) navigation stamps in seconds, ``values`` (N, K),
    ``session`` (N,) boot session of each sample (default: all 0)."""

    t: np.ndarray
    values: np.ndarray
    session: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.session is None:
            object.__setattr__(self, 'session', np.zeros(len(self.t), np.int64))

    def __len__(self) -> int:
        return len(self.t)


GNSS_COLUMNS = ('lat', 'lon', 'alt', 'fix_type', 'satellites', 'h_acc', 'v_acc')


@dataclass(frozen=True)
class NavRecords:
    """Navigation streams in ROS conventions (see module docstring).

    attitude (x, y, z, w) of FLU in ENU; position ENU metres; gnss columns :data:`GNSS_COLUMNS`
    (degrees, metres above MSL, MAVLink GPS_FIX_TYPE, count, metres with NaN when unknown); gyro FLU
    rad/s from ``gyro_source``; timesync (N, 2) pairs (requester ns, flight controller ns);
    host_envelope (M, 4) rows (session, boot s, host s, records in the window): per boot second
    the record with the least host-minus-boot difference; system_time (L, 3) rows (session,
    boot s, UNIX s); sessions: number of boot sessions (reboots + 1).
    """

    attitude: Series
    position: Series
    gnss: Series
    gyro: Series
    gyro_source: str
    position_source: str
    timesync: np.ndarray
    stats: ReadStats
    host_envelope: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    system_time: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sessions: int = 1

    def session(self, k: int, t_min: float = -math.inf) -> NavRecords:
        """The records of boot session ``k`` (stamped at or after ``t_min``) as a one-session log
        (session 0)."""
        def part(s: Series) -> Series:
            keep = (s.session == k) & (s.t >= t_min)
            return Series(s.t[keep], s.values[keep], np.zeros(int(keep.sum()), np.int64))

        def rows(table: np.ndarray) -> np.ndarray:
            out = table[(table[:, 0] == k) & (table[:, 1] >= t_min)].copy()
            out[:, 0] = 0
            return out

        return NavRecords(part(self.attitude), part(self.position), part(self.gnss),
                          part(self.gyro), self.gyro_source, self.position_source, self.timesync,
                          self.stats, rows(self.host_envelope), rows(self.system_time), 1)


def _series(rows: list[tuple[int, float, tuple[float, ...]]], width: int) -> Series:
    """Rows (session, t, values) -> a Series sorted by (session, t)."""
    if not rows:
        return Series(np.zeros(0), np.zeros((0, width)), np.zeros(0, np.int64))
    session = np.array([r[0] for r in rows], np.int64)
    t = np.array([r[1] for r in rows])
    v = np.array([r[2] for r in rows], float).reshape(len(rows), width)
    order = np.lexsort((t, session))
    session, t, v = session[order], t[order], v[order]
    keep = np.append((np.diff(t) > 0) | (np.diff(session) != 0), True)  # equal stamps: the last
    return Series(t[keep], v[keep], session[keep])


def _lla_metres(lat: float, lon: float, alt: float) -> np.ndarray:
    """Latitude/longitude (deg) and altitude (m) as locally Euclidean metres (for speeds)."""
    north = math.radians(lat) * _EARTH_RADIUS_M
    east = math.radians(lon) * _EARTH_RADIUS_M * math.cos(math.radians(lat))
    return np.array([east, north, alt])


@dataclass
class _Track:
    """Last accepted sample of one position stream and the records held back after a jump."""

    session: int
    t: float
    xyz: np.ndarray
    held: list = field(default_factory=list)  # (t, xyz, row) after a jump


class NavCollector:
    """Turns MAVLink (or DataFlash) messages into navigation records; usable incrementally."""

    def __init__(self, time_source: str = 'auto', plausibility: Plausibility = Plausibility()) -> None:
        if time_source not in TIME_SOURCES:
            raise ValueError(f'time_source must be one of {TIME_SOURCES}, got {time_source!r}')
        self.time_source = time_source
        self.plausibility = plausibility
        self.stats = ReadStats()
        self.session = 0
        self._rows: dict[str, list] = {k: [] for k in (
            'att_q', 'att_euler', 'local', 'global', 'gnss', 'timesync')}
        self._gyro: dict[str, list] = {}
        self._unix_minus_boot_us: int | None = None
        self._boot_latest: dict[Any, float] = {}
        self._envelope: dict[tuple[int, int], list] = {}  # (session, window) -> [diff, boot, n]
        self._system_time: list[tuple[int, float, float]] = []
        self._tracks: dict[str, _Track] = {}

    # ----------------------------------------------------------------- time fields
    def _stamp(self, m: Any, host_t: float | None, boot_s: float | None) -> float:
        """The record's stamp; tracks reboots and the host clock envelope on the way."""
        if boot_s is not None and math.isfinite(boot_s):
            self._track_boot(_sender(m), boot_s, host_t)
        stamp = host_t if self.time_source == 'host' or boot_s is None else boot_s
        if stamp is None:  # DataFlash logs (no host times) are read with time_source 'boot'
            raise ValueError("time_source 'host' needs host receive times")
        return stamp

    def _track_boot(self, sender: Any, boot_s: float, host_t: float | None) -> None:
        latest = self._boot_latest.get(sender)
        if latest is not None and boot_s < latest - REBOOT_BACKSTEP_S:
            self.session += 1
            self.stats.reboots += 1
            self._boot_latest.clear()
            self._unix_minus_boot_us = None
            latest = None
        self._boot_latest[sender] = boot_s if latest is None else max(latest, boot_s)
        if host_t is None or not math.isfinite(host_t):
            return
        key = (self.session, int(math.floor(boot_s / ENVELOPE_WINDOW_S)))
        diff = host_t - boot_s
        point = self._envelope.get(key)
        if point is None:
            self._envelope[key] = [diff, boot_s, 1]
        else:
            if diff < point[0]:
                point[0], point[1] = diff, boot_s
            point[2] += 1

    def _usec_to_boot(self, time_usec: int) -> float | None:
        if time_usec < _UNIX_USEC_MIN:
            return time_usec * 1e-6
        if self._unix_minus_boot_us is None:
            return None
        return (time_usec - self._unix_minus_boot_us) * 1e-6

    def _reject(self, reason: str) -> None:
        self.stats.rejected[reason] += 1

    def _put(self, rows: list, t: float, values: tuple[float, ...], checked: int = 99,
             track: str = '', xyz: np.ndarray | None = None) -> None:
        """Append ``(session, t, values)`` unless ``t`` or one of the first ``checked`` values is
        NaN/inf; a ``track`` name speed-checks ``xyz`` (metres) against that stream's last record."""
        if not (math.isfinite(t) and all(math.isfinite(v) for v in values[:checked])):
            self._reject('nonfinite')
            return
        row = (self.session, t, tuple(float(v) for v in values))
        if track and xyz is not None:  # the tracked streams pass their position
            self._speed_checked(rows, track, row, xyz)
        else:
            rows.append(row)

    def _speed_checked(self, rows: list, name: str, row: tuple, xyz: np.ndarray) -> None:
        """Append ``row`` unless it implies more than max_speed_m_s from the stream's last one; a
        record that continues the records held after a jump joins them (even once the old track,
        grown stale, would reach it), and they become the new track as the module docstring says."""
        track, t = self._tracks.get(name), row[1]
        max_speed = self.plausibility.max_speed_m_s
        if track is None or track.session != self.session:
            self._tracks[name] = _Track(self.session, t, xyz)
            rows.append(row)
            return
        if t <= track.t:  # out of order: no speed to check against
            rows.append(row)
            return
        held = track.held
        follows_held = held and t > held[-1][0] and np.linalg.norm(xyz - held[-1][1]) <= max_speed * (t - held[-1][0])
        if not follows_held and np.linalg.norm(xyz - track.xyz) <= max_speed * (t - track.t):
            held.clear()  # a spike: the held records stay rejected
            track.t, track.xyz = t, xyz
            rows.append(row)
            return
        self._reject('speed')
        if not follows_held:
            held.clear()
        held.append((t, xyz, row))
        jump_m = float(np.linalg.norm(held[0][1] - track.xyz))
        if len(held) >= _JUMP_CONFIRM and t - held[0][0] >= self.plausibility.reach_time_s(jump_m):
            self.stats.rejected['speed'] -= len(held)
            rows.extend(r for _, _, r in held)
            track.t, track.xyz, track.held = t, xyz, []

    # ----------------------------------------------------------------- MAVLink
    def add(self, msg: Any, host_t: float) -> None:
        """Add one decoded pymavlink message received (or logged) at host time ``host_t`` (s)."""
        kind = msg.get_type()
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return
        self.stats.messages += 1
        self.stats.by_type[kind] += 1
        handler(self, msg, host_t)

    def _quaternion(self, rows: list, t: float, q_ned_frd: np.ndarray) -> None:
        """Reject a non-unit quaternion (norm off by more than 1 %) instead of renormalising it."""
        if not np.isfinite(q_ned_frd).all():
            self._reject('nonfinite')
        elif abs(np.linalg.norm(q_ned_frd) - 1.0) > MAX_QUAT_NORM_ERROR:
            self._reject('quaternion')
        else:
            self._put(rows, t, tuple(ned_frd_to_enu_flu(q_ned_frd)))

    def _local_position(self, t: float, enu: tuple[float, float, float]) -> None:
        if any(math.isfinite(v) and abs(v) > MAX_POSITION_M for v in enu):
            self._reject('position')
        else:
            self._put(self._rows['local'], t, enu, track='local', xyz=np.array(enu, float))

    def _global_position(self, rows: list, name: str, t: float, values: tuple[float, ...],
                         fixed: bool = True) -> None:
        """(lat, lon, alt, ...) rows; speed-checked while ``fixed``."""
        lat, lon, alt = values[:3]
        if not all(math.isfinite(v) for v in (lat, lon, alt)):
            self._reject('nonfinite')
        elif abs(lat) > 90.0 or abs(lon) > 180.0:
            self._reject('latlon')
        elif abs(alt) > MAX_POSITION_M:
            self._reject('position')
        elif fixed:
            self._put(rows, t, values, checked=5, track=name, xyz=_lla_metres(lat, lon, alt))
        else:
            self._put(rows, t, values, checked=5)

    def _att_q(self, m: Any, host_t: float) -> None:
        t = self._stamp(m, host_t, m.time_boot_ms * 1e-3)
        self._quaternion(self._rows['att_q'], t, np.array([m.q2, m.q3, m.q4, m.q1], float))

    def _att_euler(self, m: Any, host_t: float) -> None:
        t = self._stamp(m, host_t, m.time_boot_ms * 1e-3)
        if not all(math.isfinite(v) for v in (m.roll, m.pitch, m.yaw)):
            self._reject('nonfinite')
            return
        q = ned_frd_to_enu_flu(euler_to_quat(m.roll, m.pitch, m.yaw))
        self._put(self._rows['att_euler'], t, tuple(q))

    def _local(self, m: Any, host_t: float) -> None:
        self._local_position(self._stamp(m, host_t, m.time_boot_ms * 1e-3),
                             ned_to_enu(m.x, m.y, m.z))

    def _global(self, m: Any, host_t: float) -> None:
        self._global_position(self._rows['global'], 'global',
                              self._stamp(m, host_t, m.time_boot_ms * 1e-3),
                              (m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))

    def _gps(self, m: Any, host_t: float) -> None:
        boot = self._usec_to_boot(m.time_usec)
        if boot is None and self.time_source != 'host':
            self.stats.skipped += 1
            return
        h_acc = m.h_acc * 1e-3 if getattr(m, 'h_acc', 0) else math.nan
        v_acc = m.v_acc * 1e-3 if getattr(m, 'v_acc', 0) else math.nan
        self._global_position(self._rows['gnss'], 'gnss', self._stamp(m, host_t, boot), (
            m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, m.fix_type, m.satellites_visible,
            h_acc, v_acc), fixed=m.fix_type >= 2)

    def _gyro_sample(self, m: Any, source: str, t: float | None, host_t: float | None,
                     xyz_frd: tuple[float, float, float]) -> None:
        if t is None and self.time_source != 'host':
            self.stats.skipped += 1
            return
        self._put(self._gyro.setdefault(source, []), self._stamp(m, host_t, t),
                  frd_to_flu(*xyz_frd))

    def _scaled_imu(self, m: Any, host_t: float) -> None:
        self._gyro_sample(m, m.get_type(), m.time_boot_ms * 1e-3, host_t,
                          (m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3))

    def _raw_imu(self, m: Any, host_t: float) -> None:
        self._gyro_sample(m, 'RAW_IMU', self._usec_to_boot(m.time_usec), host_t,
                          (m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3))

    def _highres_imu(self, m: Any, host_t: float) -> None:
        self._gyro_sample(m, 'HIGHRES_IMU', self._usec_to_boot(m.time_usec), host_t,
                          (m.xgyro, m.ygyro, m.zgyro))

    def _system_time_message(self, m: Any, host_t: float) -> None:
        boot_s = m.time_boot_ms * 1e-3
        self._stamp(m, host_t, boot_s)
        if m.time_unix_usec > 0:
            self._unix_minus_boot_us = m.time_unix_usec - m.time_boot_ms * 1000
            self._system_time.append((self.session, boot_s, m.time_unix_usec * 1e-6))

    def _timesync(self, m: Any, host_t: float) -> None:
        if m.tc1 != 0:  # a reply: tc1 is the flight controller's time, ts1 the requester's
            self._rows['timesync'].append((self.session, m.ts1 * 1e-9, (m.ts1, m.tc1)))

    _HANDLERS: dict[str, Callable[[NavCollector, Any, float], None]] = {
        'ATTITUDE_QUATERNION': _att_q, 'ATTITUDE': _att_euler, 'LOCAL_POSITION_NED': _local,
        'GLOBAL_POSITION_INT': _global, 'GPS_RAW_INT': _gps, 'SCALED_IMU': _scaled_imu,
        'SCALED_IMU2': _scaled_imu, 'SCALED_IMU3': _scaled_imu, 'RAW_IMU': _raw_imu,
        'HIGHRES_IMU': _highres_imu, 'SYSTEM_TIME': _system_time_message, 'TIMESYNC': _timesync,
    }

    # ----------------------------------------------------------------- DataFlash
    def add_dataflash(self, m: Any) -> None:
        """Add one DFReader message (ArduPilot ``.bin``); stamps are its ``TimeUS`` boot time."""
        kind = m.get_type()
        if kind not in _DF_KINDS or getattr(m, 'TimeUS', None) is None:
            return
        self.stats.messages += 1
        self.stats.by_type[kind] += 1
        t, rows = self._stamp(m, None, m.TimeUS * 1e-6), self._rows
        if kind == 'ATT':
            q = euler_to_quat(*np.radians([m.Roll, m.Pitch, m.Yaw]))
            self._quaternion(rows['att_euler'], t, q)
        elif kind in ('XKQ', 'XKQ1', 'NKQ1', 'NKQ'):
            self._quaternion(rows['att_q'], t, np.array([m.Q2, m.Q3, m.Q4, m.Q1], float))
        elif kind in ('XKF1', 'NKF1'):
            self._local_position(t, ned_to_enu(m.PN, m.PE, m.PD))
        elif kind == 'POS':
            self._global_position(rows['global'], 'global', t, (m.Lat, m.Lng, m.Alt))
        elif kind == 'GPS':
            self._global_position(rows['gnss'], 'gnss', t, (
                m.Lat, m.Lng, m.Alt, m.Status, m.NSats, getattr(m, 'HAcc', math.nan),
                getattr(m, 'VAcc', math.nan)), fixed=m.Status >= 2)
        elif kind == 'IMU':
            self._gyro_sample(m, 'IMU', t, None, (m.GyrX, m.GyrY, m.GyrZ))

    # ----------------------------------------------------------------- output
    def trim(self, t_min: float) -> None:
        """Keep the current boot session's records stamped at or after ``t_min`` (live links)."""
        def keep(session: int, t: float) -> bool:
            return session == self.session and t >= t_min

        for rows in [*self._rows.values(), *self._gyro.values(), self._system_time]:
            rows[:] = [r for r in rows if keep(r[0], r[1])]
        self._envelope = {k: v for k, v in self._envelope.items() if keep(k[0], v[1])}

    def records(self) -> NavRecords:
        """Snapshot of everything collected, sorted by stamp."""
        att_kind = 'att_q' if self._rows['att_q'] else 'att_euler'
        if self._rows['local']:
            position, position_source = _series(self._rows['local'], 3), 'LOCAL_POSITION_NED'
        else:
            position, position_source = _local_from_global(_series(self._rows['global'], 3)), \
                'GLOBAL_POSITION_INT'
        gyro_source = max(self._gyro, key=lambda k: len(self._gyro[k]), default='')
        timesync = np.array([r[2] for r in self._rows['timesync']], dtype=np.int64).reshape(-1, 2)
        envelope = np.array([(session, boot, boot + diff, n) for (session, _), (diff, boot, n)
                             in sorted(self._envelope.items())], float).reshape(-1, 4)
        return NavRecords(attitude=_series(self._rows[att_kind], 4), position=position,
                          gnss=_series(self._rows['gnss'], len(GNSS_COLUMNS)),
                          gyro=_series(self._gyro.get(gyro_source, []), 3),
                          gyro_source=gyro_source, position_source=position_source,
                          timesync=timesync, stats=self.stats, host_envelope=envelope,
                          system_time=np.array(self._system_time, float).reshape(-1, 3),
                          sessions=self.session + 1)


_DF_KINDS = {'ATT', 'XKQ', 'XKQ1', 'NKQ', 'NKQ1', 'XKF1', 'NKF1', 'POS', 'GPS', 'IMU'}


def _local_from_global(glob: Series) -> Series:
    """(lat, lon, alt) -> ENU metres in the tangent plane at the first sample (small areas)."""
    if not len(glob):
        return glob
    lat0, lon0, alt0 = glob.values[0]
    lat, lon, alt = glob.values.T
    east = np.radians(lon - lon0) * _EARTH_RADIUS_M * math.cos(math.radians(lat0))
    north = np.radians(lat - lat0) * _EARTH_RADIUS_M
    return Series(glob.t, np.stack([east, north, alt - alt0], axis=1), glob.session)


def _sender(m: Any) -> Any:
    """(system, component) of a MAVLink message; DataFlash messages share one sender."""
    try:
        return m.get_srcSystem(), m.get_srcComponent()
    except AttributeError:
        return 'dataflash'


# --------------------------------------------------------------------- tlog framing


