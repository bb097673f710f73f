"""Synthetic flight for the nav_bridge tests: a known trajectory written as a tlog with pymavlink.

Navigation clock: flight-controller boot seconds ``t``; image clock ``a t + b``. The tlog host
stamps are the image clock plus a link latency drawn from ``latency`` (default 0-30 ms), and random
garbage bytes sit between some records. ``outages`` are navigation-time spans without any message,
``truncate`` cuts bytes off the last record, ``system_time`` chooses the SYSTEM_TIME messages:
``unrelated`` (UNIX 1.7e9 s + boot time, not the image clock), ``image`` (the image clock) or
``none``.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from openpano_ros.core.navigation.enu_frames import euler_to_quat, ned_frd_to_enu_flu

LAT0, LON0, ALT0 = 47.3977, 8.5456, 488.0
EARTH_R = 6378137.0


def position_enu(t: np.ndarray) -> np.ndarray:
    """True ENU position (m) at navigation time t (s)."""
    t = np.asarray(t, float)
    return np.stack([5 * np.sin(0.2 * t), 3 * np.cos(0.15 * t), 10 + 0.5 * np.sin(0.3 * t)], -1)


def euler_ned(t: float) -> tuple[float, float, float]:
    """True roll, pitch, yaw (rad, FRD in NED) at navigation time t (s)."""
    return 0.2 * math.sin(0.7 * t), 0.15 * math.sin(0.5 * t + 1), 1.5 * math.sin(0.1 * t) + 0.4


def attitude_enu(t: np.ndarray) -> np.ndarray:
    """True FLU-in-ENU quaternions (x, y, z, w) at navigation times t."""
    return np.array([ned_frd_to_enu_flu(euler_to_quat(*euler_ned(x))) for x in np.atleast_1d(t)])


class Gyro:
    """Smooth random body rate (FRD, rad/s) with distinctive magnitude changes."""

    def __init__(self, seed: int = 3) -> None:
        rng = np.random.default_rng(seed)
        self.f = rng.uniform(0.2, 3.0, (3, 6))
        self.ph = rng.uniform(0, 2 * np.pi, (3, 6))
        self.amp = rng.uniform(0.1, 0.5, (3, 6))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)[:, None, None]
        return (self.amp * np.sin(2 * np.pi * self.f * t + self.ph)).sum(-1)


@dataclass
class Flight:
    """Parameters of a synthetic flight and what was written."""

    a: float = 1 + 250e-6
    b: float = 1_700_000_123.4567
    t0: float = 20.0
    duration: float = 40.0
    gaps: list[tuple[float, float]] = field(default_factory=list)  # nav-time holes in att/pos
    no_fix: list[tuple[float, float]] = field(default_factory=list)  # nav-time fix_type 0
    outages: list[tuple[float, float]] = field(default_factory=list)  # nav-time: no message
    latency: tuple[float, float] = (0.0, 0.03)
    system_time: str = 'unrelated'
    truncate: int = 0
    garbage: bool = True
    seed: int = 7
    gyro: Gyro = field(default_factory=Gyro)
    written: dict[str, int] = field(default_factory=dict)

    def image_time(self, t_nav: np.ndarray) -> np.ndarray:
        return self.a * np.asarray(t_nav) + self.b

    def nav_time(self, t_img: np.ndarray) -> np.ndarray:
        return (np.asarray(t_img) - self.b) / self.a

    def group_stamps_ns(self, rate: float = 20.0, margin: float = 0.5) -> list[int]:
        """Image-group stamps (ns) inside the flight, at ``rate`` Hz."""
        start = self.image_time(self.t0) + margin
        n = int((self.duration - 2 * margin) * rate)
        return [int(round((start + k / rate) * 1e9)) for k in range(n)]

    def image_gyro(self, rate: float = 200.0, noise: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """A gyro on the image clock (FLU rad/s; only its magnitude matters)."""
        rng = np.random.default_rng(self.seed + 1)
        t_img = np.arange(self.image_time(self.t0) + 0.37, self.image_time(self.t0 + self.duration)
                          - 0.2, 1 / rate)
        w = self.gyro(self.nav_time(t_img)) + rng.normal(0, noise, (len(t_img), 3))
        return t_img, w

    def _in(self, t: float, spans: list[tuple[float, float]]) -> bool:
        return any(lo <= t <= hi for lo, hi in spans)

    def messages(self) -> list[tuple[float, object]]:
        """(navigation time, message) for the whole flight, sorted by time."""
        mav = mavlink.MAVLink(None)
        out: list[tuple[float, object]] = []
        ms = np.arange(int(self.t0 * 1000), int((self.t0 + self.duration) * 1000) + 1)
        gyro = self.gyro(ms * 1e-3)
        for i, m in enumerate(ms):
            t = m * 1e-3
            if self._in(t, self.outages):
                continue
            if m % 5 == 0:
                g = np.clip(np.round(gyro[i] * 1000), -32767, 32767).astype(int)
                out.append((t, mav.scaled_imu_encode(int(m), 0, 0, 1000, *map(int, g), 0, 0, 0)))
            if m % 20 == 0 and not self._in(t, self.gaps):
                r, p, y = euler_ned(t)
                qx, qy, qz, qw = euler_to_quat(r, p, y)
                out.append((t, mav.attitude_quaternion_encode(int(m), qw, qx, qy, qz, 0, 0, 0)))
            if m % 20 == 10 and not self._in(t, self.gaps):
                e, n, u = position_enu(t)
                out.append((t, mav.local_position_ned_encode(int(m), n, e, -u, 0, 0, 0)))
            if m % 100 == 0:
                e, n, u = position_enu(t)
                lat = LAT0 + math.degrees(n / EARTH_R)
                lon = LON0 + math.degrees(e / (EARTH_R * math.cos(math.radians(LAT0))))
                fix = 0 if self._in(t, self.no_fix) else 3
                out.append((t, mav.gps_raw_int_encode(
                    int(m) * 1000, fix, int(round(lat * 1e7)), int(round(lon * 1e7)),
                    int(round((ALT0 + u) * 1000)), 90, 120, 0, 0, 12, 0, 800, 1200)))
            if m % 1000 == 0 and self.system_time != 'none':
                unix_us = (int(1.7e15) + int(m) * 1000 if self.system_time == 'unrelated'
                           else int(round(self.image_time(t) * 1e6)))
                out.append((t, mav.system_time_encode(unix_us, int(m))))
        return out

    def tlog_bytes(self, messages: list[tuple[float, object]] | None = None) -> bytes:
        """The flight (or ``messages``) as tlog bytes: latency-delayed host stamps, garbage."""
        rng = np.random.default_rng(self.seed)
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        garbage, out = 0, []
        for t, msg in self.messages() if messages is None else messages:
            host = self.image_time(t) + rng.uniform(*self.latency)
            out.append(struct.pack('>Q', int(host * 1e6)) + msg.pack(mav))
            mav.seq = (mav.seq + 1) % 256
            if self.garbage and rng.random() < 0.05:
                junk = rng.integers(0, 256, int(rng.integers(1, 24)), dtype=np.uint8)
                out.append(junk.tobytes())
                garbage += len(junk)
        self.written['garbage_bytes'] = garbage
        data = b''.join(out)
        return data[:len(data) - self.truncate]

    def write_tlog(self, path: str, messages: list[tuple[float, object]] | None = None) -> None:
        """Write :meth:`tlog_bytes` to ``path``."""
        with open(path, 'wb') as f:
            f.write(self.tlog_bytes(messages))
