"""nav_bridge: flight-controller pose and GNSS fix for every panorama group.

Subscribes ``group_topic`` (std_msgs/Header per image group, stamp = group image stamp) and, in
``fit`` clock mode, ``imu_topic`` (sensor_msgs/Imu on the image clock). Reads MAVLink from
``mavlink_url``: a live link (``udpin:``, ``udpout:``, ``tcp:``, a serial device with ``baud``)
polled without blocking in a timer, or a ``.tlog`` / ``.bin`` log read at start-up.

Publishes, stamped with the group stamp (relative names, in the node's namespace):
  * ``pano/nav/pose`` geometry_msgs/PoseStamped, the FLU body in the local ENU frame
    ``frame_id`` (only for groups whose pose status is ``ok``);
  * ``pano/nav/fix`` sensor_msgs/NavSatFix (frame_id of the group; status NO_FIX unless the
    fix associates ``ok``; diagonal covariance from the receiver accuracies when reported);
  * ``pano/nav/status`` diagnostic_msgs/DiagnosticStatus per group with key/values ``status``,
    ``fix_status``, ``group_stamp``, ``nav_stamp_prev``, ``nav_stamp_next`` (attitude stream),
    ``pos_stamp_prev``, ``pos_stamp_next``, ``gnss_stamp_prev``, ``gnss_stamp_next``
    (original navigation-clock stamps, ns; empty when none);
  * ``/diagnostics`` diagnostic_msgs/DiagnosticArray once per ``diagnostics_period_s`` with the
    status counts, every reader counter (garbage, CRC, truncated, unknown, skipped, reboots,
    rejected implausible records by reason), the boot sessions and the clock map.
A group waits until every navigation stream covers its stamp, or at most ``wait_s``; a live link
keeps the last ``buffer_s`` of records of the current boot session. The clock map follows
:mod:`openpano_ros.core.navigation.time_source`: with ``time_source: auto`` and ``clock_mode:
direct`` (the defaults) it comes from the log (SYSTEM_TIME, else the lower envelope of the host
stamps), computed once for a log file and every ``fit_interval_s`` over the last
``fit_window_s`` for a live link; in ``fit`` mode it is refitted every ``fit_interval_s`` from the
last ``fit_window_s`` of both gyros. Groups before the first map get ``no_clock``. When the first
10 groups or more all fall outside the navigation interval, one warning says so and names the
parameters. Bad input (missing log, unopenable link, corrupt stream, failed fit) is logged once,
counted and reported on /diagnostics; the node keeps running. What it waits for is logged once:
no ``mavlink_url`` (no navigation source), or a live link with no record NAV_WAIT_S after start.
"""
from __future__ import annotations

import math
import time
from collections import Counter, deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus
from std_msgs.msg import Header

from openpano_ros.core.navigation.clock_map import SessionClocks
from openpano_ros.core.navigation.mavlink_logs import LiveReader, is_live_url, read_log
from openpano_ros.core.navigation.mavlink_records import NavCollector, NavRecords, Plausibility
from openpano_ros.core.navigation.options import NAVIGATION_SETTINGS
from openpano_ros.core.navigation.pose_association import OK, OUTSIDE, GroupNav, associate_groups
from openpano_ros.core.navigation.time_source import NODE_OPTIONS, all_outside_message, clock_from_options
from openpano_ros.core.pipeline.settings import Setting
from openpano_ros.ros.conversions import stamp_ns
from openpano_ros.ros.nodes.common import declare_parameters, diagnostic_array, key_values, run_node

NAV_WAIT_S = 5.0  # a live link silent this long after start: say once what is waited for

S = Setting
PARAMETERS: tuple[Setting, ...] = (
    S('mavlink_url', 'udpin:0.0.0.0:14550', "MAVLink source: udpin:/udpout:/tcp: URL, serial device, or a "
      ".tlog/.bin log file; '' = none (groups get no pose)"),
    S('baud', 115200, 'serial baud rate', low=50, high=20_000_000),
    *NAVIGATION_SETTINGS,
    S('imu_topic', 'imu/data', "sensor_msgs/Imu on the image clock for clock_mode 'fit'"),
    S('fit_window_s', 60.0, 'history used by the clock fit of a live link or the gyro fit (s)', low=1.0,
      high=86400.0),
    S('fit_interval_s', 10.0, 'seconds between clock refits', low=0.1, high=86400.0),
    S('wait_s', 1.0, 'longest wait for navigation records after a group stamp (s)', low=0.0, high=600.0),
    S('buffer_s', 60.0, 'history of live records kept (s)', low=1.0, high=86400.0),
    S('poll_rate_hz', 50.0, 'live link polling and association rate (Hz)', low=1.0, high=1000.0),
    S('diagnostics_period_s', 1.0, 'period of /diagnostics (s)', low=0.01, high=3600.0),
    S('group_topic', 'pano/group', 'per-group std_msgs/Header topic'),
    S('frame_id', 'map', 'frame of the published poses (local ENU)'),
)
del S


class NavBridge(Node):
    """Associates MAVLink navigation records with per-group headers."""

    def __init__(self, **kwargs) -> None:
        super().__init__('nav_bridge', **kwargs)
        self.p = declare_parameters(self, PARAMETERS)
        self.counts: Counter = Counter()
        self._logged: set[str] = set()
        self._pending: deque[tuple[Header, float]] = deque()
        self._imu: deque[tuple[float, float, float, float]] = deque()
        self._last_fit = -math.inf
        self._fit_error = ''
        self._outside_warning = ''
        self._dirty = False
        self._live: LiveReader | None = None
        self.records: NavRecords = NavCollector().records()
        self.clock: SessionClocks | None = None
        opened = self._open_source()
        mode = self.p['clock_mode']
        self._refit = mode == 'fit' or (self._live is not None and self.p['time_source'] == 'auto'
                                        and mode == 'direct')
        if not self._refit and opened:
            try:
                self.clock = self._clock_map(self.records)
                self.get_logger().info(self.clock.describe())
            except ValueError as exc:
                self._error(f'clock: {exc}')
        if mode == 'fit':
            self.create_subscription(  # best effort matches either publisher kind
                Imu, self.p['imu_topic'], self._on_imu,
                QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.pose_pub = self.create_publisher(PoseStamped, 'pano/nav/pose', 10)
        self.fix_pub = self.create_publisher(NavSatFix, 'pano/nav/fix', 10)
        self.status_pub = self.create_publisher(DiagnosticStatus, 'pano/nav/status', 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(Header, self.p['group_topic'], self._on_group,
                                 QoSProfile(depth=100))
        self.create_timer(1.0 / self.p['poll_rate_hz'], self._tick)
        self.create_timer(self.p['diagnostics_period_s'], self._publish_diagnostics)
        self._received = 0  # records read from a live link
        if self._live is not None:
            self._wait_timer = self.create_timer(NAV_WAIT_S, self._report_waiting)

    def _report_waiting(self) -> str | None:
        """Once, NAV_WAIT_S after start: with no record from the live link yet, log (and return)
        what the node waits for."""
        self._wait_timer.cancel()
        if self._received:
            return None
        text = (f"no MAVLink message on {self.p['mavlink_url']} (mavlink_url) for {NAV_WAIT_S:g} s; waiting for it "
                f"and for groups on {self.resolve_topic_name(self.p['group_topic'])}")
        self.get_logger().warning(text)
        return text

    # ------------------------------------------------------------------ inputs
    def _error(self, text: str) -> None:
        self.counts['errors'] += 1
        if text not in self._logged:
            self._logged.add(text)
            self.get_logger().error(text)

    def _open_source(self) -> bool:
        url = self.p['mavlink_url']
        if not url:
            self.get_logger().warning(f"no mavlink_url: no navigation source, the groups on "
                                      f"{self.resolve_topic_name(self.p['group_topic'])} get no pose or fix "
                                      f"(set mavlink_url to a link or a .tlog/.bin log)")
            return False
        try:
            if is_live_url(url):
                clock = lambda: self.get_clock().now().nanoseconds * 1e-9  # noqa: E731
                self._live = LiveReader(url, self.p['baud'], self.p['time_source'], clock, self._plausibility())
            else:
                self.records = read_log(url, self.p['time_source'], self._plausibility())
                self.get_logger().info(f'{url}: {self.records.stats.summary()} '
                                       f'(sessions {self.records.sessions})')
            return True
        except (OSError, ValueError) as exc:
            self._error(f'MAVLink source {url!r}: {exc}')
            return False

    def _plausibility(self) -> Plausibility:
        return Plausibility(self.p['max_speed_m_s'], self.p['max_accel_m_s2'])

    def _clock_map(self, records: NavRecords, imu: tuple | None = None) -> SessionClocks:
        return clock_from_options(records, time_source=self.p['time_source'],
                                  clock=self.p['clock_mode'], clock_a=self.p['clock_a'],
                                  clock_b=self.p['clock_b'], imu=imu,
                                  log=self.p['mavlink_url'], options=NODE_OPTIONS)

    def _on_group(self, msg: Header) -> None:
        self._pending.append((msg, time.monotonic()))

    def _on_imu(self, msg: Imu) -> None:
        w = msg.angular_velocity
        self._imu.append((stamp_ns(msg) * 1e-9, w.x, w.y, w.z))
        while self._imu[-1][0] - self._imu[0][0] > self.p['fit_window_s']:
            self._imu.popleft()

    # ------------------------------------------------------------------ work
    def _tick(self) -> None:
        if self._live is not None:
            received = self._live.poll()
            self._received += received
            self._dirty |= received > 0
            if self._dirty and self._pending:
                self._refresh_live(self._live)
        if self._refit and time.monotonic() - self._last_fit >= self.p['fit_interval_s']:
            self._fit()
        self._associate_ready()

    def _refresh_live(self, live: LiveReader) -> None:
        """Snapshot of the live records: the current boot session only."""
        collector = live.collector
        records, self._dirty = collector.records(), False
        self.records = records.session(records.sessions - 1) if records.sessions > 1 else records
        if len(self.records.attitude):
            collector.trim(self.records.attitude.t[-1] - self.p['buffer_s'])

    def _fit(self) -> None:
        self._last_fit = time.monotonic()
        records, imu = self.records, None
        if self._live is not None:  # a log is searched whole, a live link over the fit window
            self._refresh_live(self._live)
            records = self.records
            latest = records.gyro.t if self.p['clock_mode'] == 'fit' else records.host_envelope[:, 1]
            if not len(latest):
                return
            records = records.session(0, latest[-1] - self.p['fit_window_s'])
        if self.p['clock_mode'] == 'fit':
            if len(self._imu) < 2 or len(records.gyro) < 2:
                return
            arr = np.array(self._imu)
            imu = (arr[:, 0], arr[:, 1:])
        try:
            self.clock = self._clock_map(records, imu)
            self._fit_error = ''
            self.get_logger().info(self.clock.describe())
        except ValueError as exc:
            self.counts['fit_failures'] += 1
            self._fit_error = str(exc)
            self.get_logger().warning(self._fit_error, throttle_duration_sec=30.0)

    def _covered(self, stamp_s: float) -> bool:
        if self.clock is None:
            return False
        if self._live is None:
            return True
        cmap = self.clock.map_for(self.records.sessions - 1)
        streams = (self.records.attitude, self.records.position, self.records.gnss)
        return cmap is not None and all(len(s) and cmap.apply(s.t[-1]) >= stamp_s for s in streams)

    def _associate_ready(self) -> None:
        now = time.monotonic()
        ready: list[Header] = []
        while self._pending:
            header, received = self._pending[0]
            if not (self._covered(stamp_ns(header) * 1e-9) or now - received >= self.p['wait_s']):
                break
            ready.append(header)
            self._pending.popleft()
        if not ready:
            return
        nav = associate_groups([stamp_ns(h) for h in ready], self.records, self.clock,
                               self.p['max_gap_s'], self.p['gnss_max_gap_s'])
        for header, g in zip(ready, nav):
            self._publish(header, g)
        self._warn_if_all_outside(nav)

    def _warn_if_all_outside(self, nav: list[GroupNav]) -> None:
        """Once: the first 10 or more groups all outside the navigation interval."""
        total = sum(v for k, v in self.counts.items() if k.startswith('pose_'))
        if self._outside_warning or total < 10 or self.counts[f'pose_{OUTSIDE}'] != total or self.clock is None:
            return  # (without a clock map no group is outside)
        message = all_outside_message(nav, self.records, self.clock, NODE_OPTIONS)
        if message:
            self._outside_warning = f'{total} groups, none associated: {message}'
            self.get_logger().warning(self._outside_warning)

    # ------------------------------------------------------------------ outputs
    def _publish(self, header: Header, g: GroupNav) -> None:
        self.counts[f'pose_{g.status}'] += 1
        self.counts[f'fix_{g.fix_status}'] += 1
        if g.status == OK:
            pose = PoseStamped()
            pose.header.stamp, pose.header.frame_id = header.stamp, self.p['frame_id']
            p, q = pose.pose.position, pose.pose.orientation
            p.x, p.y, p.z = g.position
            q.x, q.y, q.z, q.w = g.orientation
            self.pose_pub.publish(pose)
        self.fix_pub.publish(self._fix(header, g))
        level = DiagnosticStatus.OK if g.status == OK and g.fix_status == OK \
            else DiagnosticStatus.WARN
        self.status_pub.publish(DiagnosticStatus(
            level=level, name=f'{self.get_fully_qualified_name()}: group', message=g.status,
            hardware_id=self.p['mavlink_url'], values=key_values({
                'status': g.status, 'fix_status': g.fix_status, 'group_stamp': g.stamp_ns,
                'nav_stamp_prev': g.nav_stamp_prev_ns, 'nav_stamp_next': g.nav_stamp_next_ns,
                'pos_stamp_prev': g.pos_stamp_prev_ns, 'pos_stamp_next': g.pos_stamp_next_ns,
                'gnss_stamp_prev': g.gnss_stamp_prev_ns,
                'gnss_stamp_next': g.gnss_stamp_next_ns})))

    @staticmethod
    def _fix(header: Header, g: GroupNav) -> NavSatFix:
        fix = NavSatFix(header=header)
        fix.status.service = NavSatStatus.SERVICE_GPS
        gnss = g.gnss
        if g.fix_status != OK:
            fix.status.status = NavSatStatus.STATUS_NO_FIX
            fix.latitude = fix.longitude = fix.altitude = math.nan
            return fix
        fix_type = int(gnss['fix_type'])
        fix.status.status = (NavSatStatus.STATUS_GBAS_FIX if fix_type >= 5 else
                             NavSatStatus.STATUS_SBAS_FIX if fix_type == 4 else
                             NavSatStatus.STATUS_FIX)
        fix.latitude, fix.longitude, fix.altitude = gnss['lat'], gnss['lon'], gnss['alt']
        h, v = gnss['h_acc'], gnss['v_acc']
        if math.isfinite(h) and math.isfinite(v):
            fix.position_covariance = [h * h, 0.0, 0.0, 0.0, h * h, 0.0, 0.0, 0.0, v * v]
            fix.position_covariance_type = NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN
        return fix

    def _publish_diagnostics(self) -> None:
        stats = (self._live.collector.stats if self._live is not None
                 else self.records.stats).as_dict()
        values: dict[str, object] = {**dict(sorted(self.counts.items())), **stats, 'sessions': self.records.sessions,
                  'pending': len(self._pending)}
        if self.p['clock_mode'] == 'fit':
            values['imu_samples'] = len(self._imu)
        cmap = self.clock.map_for(self.records.sessions - 1) if self.clock is not None else None
        if cmap is not None:
            values.update(clock_mode=cmap.mode, clock_a=repr(cmap.a), clock_b=repr(cmap.b),
                          clock_drift_ppm=round(cmap.drift_ppm, 3),
                          clock_residual_s=cmap.residual_s, clock_anchors=cmap.anchors,
                          clock_records=cmap.records)
        if self.clock is not None and self.clock.notes:
            values['clock_notes'] = ' | '.join(self.clock.notes)
        if self._logged:
            level, message = DiagnosticStatus.ERROR, sorted(self._logged)[-1]
        elif self.clock is None:
            level, message = DiagnosticStatus.WARN, self._fit_error or (
                'no clock map yet' if self.p['mavlink_url'] else 'no mavlink_url: no navigation source')
        elif self._outside_warning:
            level, message = DiagnosticStatus.WARN, self._outside_warning
        else:
            level, message = DiagnosticStatus.OK, 'ok'
        status = DiagnosticStatus(level=level, name=f'{self.get_fully_qualified_name()}: navigation', message=message,
                                  hardware_id=self.p['mavlink_url'], values=key_values(values))
        self.diag_pub.publish(diagnostic_array(self, status))

    def destroy_node(self) -> None:
        if self._live is not None:
            self._live.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """`ros2 run openpano_ros nav_bridge [--ros-args ...]`."""
    run_node(NavBridge, args)


if __name__ == '__main__':
    main()
