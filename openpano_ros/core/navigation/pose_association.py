"""Navigation state at image-group timestamps (ROS-free), paper Eq. (pose-interpolation).

Each navigation stream (attitude, position, GNSS) is brought to the image clock with a
:class:`~openpano_ros.core.navigation.clock_map.ClockMap`. For a group stamp ``t_g`` with
``t~_k <= t_g <= t~_{k+1}`` and ``lambda = (t_g - t~_k) / (t~_{k+1} - t~_k)``:

* position: ``p_g = (1 - lambda) p_k + lambda p_{k+1}``;
* attitude: the sign of ``q_{k+1}`` is chosen so that ``q_k . q_{k+1} >= 0`` (shortest arc), then
  SLERP with ``Omega = arccos(q_k . q_{k+1})``; when ``sin(Omega)`` falls below 1e-9 the
  normalised linear interpolation (its limit) is used;
* GNSS: latitude, longitude and altitude linear in lambda; fix type, satellites and accuracies
  of the nearer record. The fix is ``no_fix`` unless both bracketing records have a 2D fix or
  better (GPS_FIX_TYPE >= 2).

Status per stream: ``ok``; ``outside`` (before the first or after the last record, or no record);
``gap`` (the bracketing records are more than ``max_gap_s`` apart); ``no_clock`` (no clock map
yet). The pose status is the worse of the attitude and position statuses. The original
navigation stamps (navigation clock, ns) of the bracketing records are kept; outside the
recorded interval only the nearer end is given.

Boot sessions (flight-controller reboots) are associated one by one, each with its clock map, and
never bracket across each other: a group inside exactly one session's interval takes that
session's result; a group between two sessions, or inside several (a clock map that does not
separate them), is ``reboot``; a group before or after all of them is ``outside`` of the nearest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openpano_ros.core.navigation.clock_map import ClockMap, SessionClocks
from openpano_ros.core.navigation.mavlink_records import GNSS_COLUMNS, NavRecords, Series

OK, OUTSIDE, GAP, NO_FIX, NO_CLOCK, REBOOT = 'ok', 'outside', 'gap', 'no_fix', 'no_clock', 'reboot'
STATUSES = (OK, OUTSIDE, GAP, NO_FIX, NO_CLOCK, REBOOT)
_RANK = {OK: 0, GAP: 1, OUTSIDE: 2, REBOOT: 3, NO_CLOCK: 4}
_FIX_2D = 2


def slerp(q0: np.ndarray, q1: np.ndarray, lam: np.ndarray | float,
          eps: float = 1e-9) -> np.ndarray:
    """Shortest-arc SLERP of (..., 4) unit quaternions; NLERP where ``sin(Omega) < eps``."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    lam = np.asarray(lam, float)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    omega = np.arccos(np.clip(np.abs(dot), -1.0, 1.0))
    sin_omega = np.sin(omega)
    small = sin_omega < eps
    safe = np.where(small, 1.0, sin_omega)
    w0 = np.where(small, 1 - lam, np.sin((1 - lam) * omega) / safe)
    w1 = np.where(small, lam, np.sin(lam * omega) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Bracket:
    """Per query: indices of the bracketing records (-1: none), lambda and status."""

    prev: np.ndarray
    next: np.ndarray
    lam: np.ndarray
    status: np.ndarray


def bracket(times: np.ndarray, t_query: np.ndarray, max_gap_s: float) -> Bracket:
    """Find ``times[k] <= t <= times[k+1]`` for every query ``t`` (``times`` sorted)."""
    t_query = np.asarray(t_query, float)
    n, m = len(times), len(t_query)
    if n == 0:
        none = np.full(m, -1)
        return Bracket(none, none.copy(), np.zeros(m), np.full(m, OUTSIDE, dtype=object))
    k = np.clip(np.searchsorted(times, t_query, side='right') - 1, 0, max(n - 2, 0))
    k1 = np.minimum(k + 1, n - 1)
    span = times[k1] - times[k]
    lam = np.where(span > 0, (t_query - times[k]) / np.where(span > 0, span, 1.0), 0.0)
    before, after = t_query < times[0], t_query > times[-1]
    status = np.where(before | after, OUTSIDE, np.where(span > max_gap_s, GAP, OK)).astype(object)
    prev = np.where(before, -1, np.where(after, n - 1, k))
    nxt = np.where(after, -1, np.where(before, 0, k1))
    return Bracket(prev, nxt, np.clip(lam, 0.0, 1.0), status)


@dataclass(frozen=True)
class GroupNav:
    """Navigation state associated with one image group (NaN where the status is not ok)."""

    stamp_ns: int
    status: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    nav_stamp_prev_ns: int | None
    nav_stamp_next_ns: int | None
    pos_stamp_prev_ns: int | None
    pos_stamp_next_ns: int | None
    fix_status: str
    gnss: dict[str, float]
    gnss_stamp_prev_ns: int | None
    gnss_stamp_next_ns: int | None


def _stamp_ns(series: Series, index: int) -> int | None:
    return None if index < 0 else int(round(series.t[index] * 1e9))


def _worse(a: str, b: str) -> str:
    return a if _RANK[a] >= _RANK[b] else b


def session_interval(records: NavRecords, clock: ClockMap) -> tuple[float, float] | None:
    """Image-clock interval (s) covered by both the attitude and the position records."""
    if not (len(records.attitude) and len(records.position)):
        return None
    lo = max(clock.apply(records.attitude.t[0]), clock.apply(records.position.t[0]))
    hi = min(clock.apply(records.attitude.t[-1]), clock.apply(records.position.t[-1]))
    return float(lo), float(hi)


def associate_groups(stamps_ns: list[int] | np.ndarray, records: NavRecords,
                     clock: ClockMap | SessionClocks | None, max_gap_s: float = 0.2,
                     gnss_max_gap_s: float = 1.0) -> list[GroupNav]:
    """Associate attitude, position and GNSS with every group stamp (image clock, ns).

    ``clock``: one map for every boot session, or a :class:`SessionClocks`.
    """
    stamps = [int(s) for s in stamps_ns]
    clocks = clock if isinstance(clock, SessionClocks) or clock is None else SessionClocks((clock,))
    if clocks is None:
        return [_unassociated(s, NO_CLOCK) for s in stamps]
    if records.sessions <= 1:
        return _associate_session(stamps, records, clocks.map_for(0), max_gap_s, gnss_max_gap_s)
    parts, intervals = [], []
    for k in range(records.sessions):
        session, cmap = records.session(k), clocks.map_for(k)
        if cmap is None:
            continue
        interval = session_interval(session, cmap)
        if interval is not None:
            parts.append(_associate_session(stamps, session, cmap, max_gap_s, gnss_max_gap_s))
            intervals.append(interval)
    if not parts:
        return _associate_session(stamps, records.session(0), clocks.map_for(0), max_gap_s,
                                  gnss_max_gap_s)
    out = []
    for i, stamp in enumerate(stamps):
        t = stamp * 1e-9
        inside = [k for k, (lo, hi) in enumerate(intervals) if lo <= t <= hi]
        before = any(hi < t for _, hi in intervals)
        after = any(lo > t for lo, _ in intervals)
        if len(inside) == 1:
            out.append(parts[inside[0]][i])
        elif inside or (before and after):
            out.append(_unassociated(stamp, REBOOT))
        else:  # before or after every session: outside of the nearest one
            k = (min if after else max)(range(len(intervals)), key=lambda j: intervals[j][0])
            out.append(parts[k][i])
    return out


def _associate_session(stamps: list[int], records: NavRecords, clock: ClockMap | None,
                       max_gap_s: float, gnss_max_gap_s: float) -> list[GroupNav]:
    """One boot session: every group stamp against its streams."""
    if clock is None:
        return [_unassociated(s, NO_CLOCK) for s in stamps]
    t_g = np.array(stamps, dtype=np.int64) * 1e-9
    att = bracket(clock.apply(records.attitude.t), t_g, max_gap_s)
    pos = bracket(clock.apply(records.position.t), t_g, max_gap_s)
    gps = bracket(clock.apply(records.gnss.t), t_g, gnss_max_gap_s)
    out = []
    for i, stamp in enumerate(stamps):
        status = _worse(att.status[i], pos.status[i])
        position, orientation = (np.nan, np.nan, np.nan), (np.nan, np.nan, np.nan, np.nan)
        if status == OK:
            p0, p1 = records.position.values[pos.prev[i]], records.position.values[pos.next[i]]
            x, y, z = (float(v) for v in (1 - pos.lam[i]) * p0 + pos.lam[i] * p1)
            position = (x, y, z)
            q = slerp(records.attitude.values[att.prev[i]], records.attitude.values[att.next[i]],
                      att.lam[i])
            qx, qy, qz, qw = (float(v) for v in q)
            orientation = (qx, qy, qz, qw)
        fix_status, gnss = _gnss_at(records.gnss, gps, i)
        out.append(GroupNav(
            stamp_ns=stamp, status=status, position=position, orientation=orientation,
            nav_stamp_prev_ns=_stamp_ns(records.attitude, att.prev[i]),
            nav_stamp_next_ns=_stamp_ns(records.attitude, att.next[i]),
            pos_stamp_prev_ns=_stamp_ns(records.position, pos.prev[i]),
            pos_stamp_next_ns=_stamp_ns(records.position, pos.next[i]),
            fix_status=fix_status, gnss=gnss,
            gnss_stamp_prev_ns=_stamp_ns(records.gnss, gps.prev[i]),
            gnss_stamp_next_ns=_stamp_ns(records.gnss, gps.next[i])))
    return out


def _gnss_at(gnss: Series, br: Bracket, i: int) -> tuple[str, dict[str, float]]:
    empty: dict[str, float] = dict.fromkeys(GNSS_COLUMNS, np.nan)
    if br.status[i] != OK:
        return br.status[i], empty
    g0, g1, lam = gnss.values[br.prev[i]], gnss.values[br.next[i]], br.lam[i]
    if min(g0[3], g1[3]) < _FIX_2D:
        return NO_FIX, {**empty, 'fix_type': float((g0 if lam < 0.5 else g1)[3])}
    near = g0 if lam < 0.5 else g1
    lla = (1 - lam) * g0[:3] + lam * g1[:3]
    values = dict(zip(GNSS_COLUMNS, (*lla, *near[3:])))
    return OK, {k: float(v) for k, v in values.items()}


def _unassociated(stamp: int, status: str) -> GroupNav:
    return GroupNav(stamp, status, (np.nan, np.nan, np.nan), (np.nan, np.nan, np.nan, np.nan), None, None, None, None,
                    status, dict.fromkeys(GNSS_COLUMNS, np.nan), None, None)
