"""Which clock map brings a log's navigation stamps to the image clock (ROS-free).

Options, as the CLI and the node name them: ``time_source`` (``auto`` | ``boot`` | ``host``) and
``clock`` (``direct`` | ``fit`` | ``fixed``).

* ``clock fixed``: ``t_img = clock_a t_nav + clock_b`` for every boot session.
* ``clock fit``: per boot session, the gyro-magnitude fit against an image-clock IMU.
* ``clock direct`` with ``time_source`` ``boot`` or ``host``: the stamps already are image-clock
  stamps (a = 1, b = 0).
* ``clock direct`` with ``time_source auto`` (the default): per boot session, the flight
  controller's SYSTEM_TIME (boot -> UNIX) when it is present, consistent (pairs on one line) and
  agrees with the host stamps (within ``SYSTEM_TIME_TOLERANCE_S`` of their lower envelope), else
  the lower-envelope fit of the tlog / receive host stamps (host clock = image clock).

The result is one :class:`SessionClocks`; a session without a map leaves its groups
``no_clock``.
"""
from __future__ import annotations

import numpy as np

from openpano_ros.core.navigation.clock_map import (
    ClockMap,
    SessionClocks,
    fit_gyro_clock,
    fit_host_clock,
    fit_system_time,
    make_clock_map,
)
from openpano_ros.core.navigation.mavlink_records import ENVELOPE_WINDOW_S, TIME_SOURCES, NavRecords
from openpano_ros.core.navigation.pose_association import OUTSIDE, GroupNav, session_interval

SYSTEM_TIME_TOLERANCE_S = 0.05
CLI_OPTIONS = ('--time-source auto|boot|host, --clock fit --imu-topic TOPIC, '
               '--clock fixed --clock-a A --clock-b B')
NODE_OPTIONS = ('parameters time_source (auto|boot|host), clock_mode fit with imu_topic, '
                'clock_mode fixed with clock_a/clock_b')


def _auto_clock(records: NavRecords) -> tuple[ClockMap, str]:
    """One session's map from SYSTEM_TIME or the host envelope; a note when SYSTEM_TIME lost."""
    env, pairs = records.host_envelope, records.system_time
    host = system = None
    errors = []
    if len(env):
        try:
            host = fit_host_clock(env[:, 1], env[:, 2], env[:, 3], window_s=ENVELOPE_WINDOW_S)
        except ValueError as exc:
            errors.append(f'host stamps: {exc}')
    if len(pairs):
        try:
            system = fit_system_time(pairs[:, 1], pairs[:, 2])
        except ValueError as exc:
            errors.append(f'SYSTEM_TIME: {exc}')
    if system is not None and host is not None:
        mid = 0.5 * (env[0, 1] + env[-1, 1])
        offset = float(host.apply(mid) - system.apply(mid))
        if abs(offset) <= SYSTEM_TIME_TOLERANCE_S:
            return system, ''
        return host, (f'SYSTEM_TIME not used: {offset:+.3f} s from the host stamps '
                      f'(tolerance {SYSTEM_TIME_TOLERANCE_S:g} s)')
    if system is not None:
        return system, ''
    if host is not None and host.mode == 'host_offset':
        errors.append(f'host stamps: offset only, drift held at zero ({host.anchors} of the 3 one-second '
                      'windows a drift fit needs)')
    if host is not None:
        return host, '; '.join(errors)
    raise ValueError('; '.join(errors) or 'no host stamps and no SYSTEM_TIME')


def clock_from_options(records: NavRecords, *, time_source: str = 'auto', clock: str = 'direct',
                       clock_a: float = 1.0, clock_b: float = 0.0,
                       imu: tuple[np.ndarray, np.ndarray] | None = None,
                       log: str = 'the log', options: str = CLI_OPTIONS) -> SessionClocks:
    """The clock maps the options choose for ``records`` (see the module docstring).

    ``imu`` is (t_img s (N,), gyro rad/s (N, 3)) on the image clock, needed by ``clock='fit'``;
    ``log`` names the source and ``options`` the alternatives in errors. Raises ValueError (one
    line) when no session gets a map.
    """
    if time_source not in TIME_SOURCES:
        raise ValueError(f'time source must be one of {TIME_SOURCES}, got {time_source!r}')
    if clock == 'fixed' or (clock == 'direct' and time_source != 'auto'):
        return SessionClocks((make_clock_map(clock, clock_a, clock_b),))
    if clock == 'fit' and imu is None:
        raise ValueError('clock fit needs a gyro on the image clock (--imu-topic / imu_topic)')
    if clock not in ('direct', 'fit'):
        make_clock_map(clock)  # raises naming the modes
    maps: list[ClockMap | None] = []
    notes: list[str] = []
    for k in range(records.sessions):
        session = records.session(k)
        prefix = f'session {k}: ' if records.sessions > 1 else ''
        try:
            if clock == 'fit':
                if not len(session.gyro):
                    raise ValueError(f'clock fit: {log} has no gyroscope messages')
                assert imu is not None  # checked above: clock fit needs a gyro
                maps.append(fit_gyro_clock(session.gyro.t, session.gyro.values, *imu))
            else:
                cmap, note = _auto_clock(session)
                maps.append(cmap)
                if note:
                    notes.append(prefix + note)
        except ValueError as exc:
            maps.append(None)
            notes.append(f'{prefix}{exc}')
    if all(m is None for m in maps):
        raise ValueError(f'{log}: no clock map ({"; ".join(notes)}); try {options}')
    return SessionClocks(tuple(maps), tuple(notes))


def all_outside_message(nav: list[GroupNav], records: NavRecords, clocks: SessionClocks,
                        options: str = CLI_OPTIONS) -> str | None:
    """One line when every group is ``outside`` the navigation interval, naming the options."""
    if not nav or any(g.status != OUTSIDE for g in nav):
        return None
    t = np.array([g.stamp_ns for g in nav]) * 1e-9
    spans = []
    for k in range(records.sessions):
        cmap = clocks.map_for(k)
        span = session_interval(records.session(k), cmap) if cmap is not None else None
        if span is not None:
            spans.append(f'{span[0]:.3f}..{span[1]:.3f} s')
    where = ('navigation records on the image clock: ' + ', '.join(spans) if spans
             else 'no attitude and position records')
    modes = '/'.join(sorted({m.mode for m in clocks.maps if m is not None}))
    return (f'all {len(nav)} groups ({t.min():.3f}..{t.max():.3f} s) are outside the navigation '
            f'interval ({where}; clock {modes}); try {options}')
