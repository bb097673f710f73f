"""nav_bridge: flight-controller pose and GNSS fix for every panorama group.

Subscribes ``group_topic`` (std_msgs/Header per image group, stamp = group image stamp) and, in
``fit`` clock mode, ``imu_topic`` (sensor_msgs/Imu on the image clock). Reads MAVLink from
``mavlink_url``: a live link (``udpin:``, ``udpout:``, ``tcp:``, a serial device with ``baud``)
polled without blocking in a timer, or a ``.tlog`` / ``.bin`` log read at start-up.

Publishes, stamped with the group stamp:
  * ``/pano/nav/pose`` geometry_msgs/PoseStamped, the FLU body in the local ENU frame
    ``frame_id`` (only for groups whose pose status is ``ok``);
  * ``/pano/nav/fix`` sensor_msgs/NavSatFix (frame_id of the group; status NO_FIX unless the
    fix associates ``ok``; diagonal covariance from the receiver accuracies when reported);
  * ``/pano/nav/status`` diagnostic_msgs/DiagnosticStatus per group with key/values ``status``,
    ``fix_status``, ``group_stamp``, ``nav_stamp_prev``, ``nav_stamp_next`` (attitude stream),
    ``pos_stamp_prev``, ``pos_stamp_next``, ``gnss_stamp_prev``, ``gnss_stamp_next``
    (original navigation-clock stamps, ns; empty when none);
  * ``/diagnostics`` diagnostic_msgs/DiagnosticArray once per ``diagnostics_period_s`` with the
    status counts, reader counters and the clock map.
A group waits until every navigation stream covers its stamp, or at most ``wait_s``; a live link
keeps the last ``buffer_s`` of records. In fit mode the clock map is refitted every
``fit_interval_s`` from the last ``fit_window_s`` of both gyros; groups before the first
successful fit get ``no_clock``. Bad input (missing log, unopenable link, corrupt stream, failed
fit) is logged once, counted and reported on /diagnostics; the node keeps running.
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

from openpano_ros.ros.conversions import stamp_ns
from openpano_ros.core.navigation.clock_map import ClockMap, fit_gyro_clock, make_clock_map
from openpano_ros.core.navigation.mavlink_records import LiveReader, NavCollector, NavRecords, is_live_url, read_log
from openpano_ros.core.navigation.pose_association import OK, GroupNav, associate_groups
from openpano_ros.ros.nodes.common import declare_parameters, diagnostic_array, key_values, run_node

PARAMETERS = {  # name: (default, description)
    'mavlink_url': ('udpin:0.0.0.0:14550', 'MAVLink source: udpin:/udpout:/tcp: URL, serial '
                    'device, or a .tlog/.bin log file'),
    'baud': (115200, 'serial baud rate'),
    'time_source': ('boot', "navigation stamps: 'boot' (message time fields) or 'host' "
                    '(tlog stamp / receive time)'),
    'clock_mode': ('direct', "navigation -> image clock: 'direct', 'fit' (gyro) or 'fixed'"),
    'clock_a': (1.0, "drift a of t_img = a t_nav + b ('fixed' mode)"),
    'clock_b': (0.0, "offset b (s) of t_img = a t_nav + b ('fixed' mode)"),
    'imu_topic': ('/imu/data', "sensor_msgs/Imu on the image clock for 'fit' mode"),
    'fit_window_s': (60.0, 'gyro history used by the clock fit (s)'),
    'fit_interval_s': (10.0, 'seconds between clock refits'),
    'max_gap_s': (0.2, 'longest accepted gap between bracketing navigation records (s)'),
    'gnss_max_gap_s': (1.0, 'longest accepted gap between bracketing GNSS records (s)'),
    'wait_s': (1.0, 'longest wait for navigation records after a group stamp (s)'),
    'buffer_s': (60.0, 'history of live records kept (s)'),
    'poll_rate_hz': (50.0, 'live link polling and association rate (Hz)'),
    'diagnostics_period_s': (1.0, 'period of /diagnostics (s)'),
    'group_topic': ('/pano/group', 'per-group std_msgs/Header topic'),
    'frame_id': ('map', 'frame of the published poses (local ENU)'),
}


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
        self._dirty = False
        self._live: LiveReader | None = None
        self.records: NavRecords = NavCollector().records()
        self.clock: ClockMap | None = None
        self._open_source()
        if self.p['clock_mode'] != 'fit':
            try:
                self.clock = make_clock_map(self.p['clock_mode'], self.p['clock_a'],
                                            self.p['clock_b'])
            except ValueError as exc:
                self._error(f'clock_mode: {exc}')
        else:
            self.create_subscription(  # best effort matches either publisher kind
                Imu, self.p['imu_topic'], self._on_imu,
                QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.pose_pub = self.create_publisher(PoseStamped, '/pano/nav/pose', 10)
        self.fix_pub = self.create_publisher(NavSatFix, '/pano/nav/fix', 10)
        self.status_pub = self.create_publisher(DiagnosticStatus, '/pano/nav/status', 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(Header, self.p['group_topic'], self._on_group,
                                 QoSProfile(depth=100))
        self.create_timer(1.0 / self.p['poll_rate_hz'], self._tick)
        self.create_timer(self.p['diagnostics_period_s'], self._publish_diagnostics)

    # ------------------------------------------------------------------ inputs
    def _error(self, text: str) -> None:
        self.counts['errors'] += 1
        if text not in self._logged:
            self._logged.add(text)
            self.get_logger().error(text)

    def _open_source(self) -> None:
        url = self.p['mavlink_url']
        try:
            if is_live_url(url):
                clock = lambda: self.get_clock().now().nanoseconds * 1e-9  # noqa: E731
                self._live = LiveReader(url, self.p['baud'], self.p['time_source'], clock)
            else:
                self.records = read_log(url, self.p['time_source'])
                self.get_logger().info(f'{url}: {self.records.stats.messages} MAVLink messages')
        except (OSError, ValueError) as exc:
            self._error(f'MAVLink source {url!r}: {exc}')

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
            self._dirty |= self._live.poll() > 0
            if self._dirty and self._pending:
                self._refresh_live()
        if self.p['clock_mode'] == 'fit' and time.monotonic() - self._last_fit \
                >= self.p['fit_interval_s']:
            self._fit()
        self._associate_ready()

    def _refresh_live(self) -> None:
        collector = self._live.collector
        self.records, self._dirty = collector.records(), False
        if len(self.records.attitude):
            collector.trim(self.records.attitude.t[-1] - self.p['buffer_s'])

    def _fit(self) -> None:
        self._last_fit = time.monotonic()
        if self._live is not None:
            self._refresh_live()
        t, w = self.records.gyro.t, self.records.gyro.values
        if len(self._imu) < 2 or len(t) < 2:
            return
        if self._live is not None:  # a log is searched whole, a live link over the fit window
            keep = t >= t[-1] - self.p['fit_window_s']
            t, w = t[keep], w[keep]
        imu = np.array(self._imu)
        try:
            self.clock = fit_gyro_clock(t, w, imu[:, 0], imu[:, 1:])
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
        streams = (self.records.attitude, self.records.position, self.records.gnss)
        return all(len(s) and self.clock.apply(s.t[-1]) >= stamp_s for s in streams)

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
            level=level, name='nav_bridge: group', message=g.status,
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
        values = {**dict(sorted(self.counts.items())), **stats, 'pending': len(self._pending)}
        if self.p['clock_mode'] == 'fit':
            values['imu_samples'] = len(self._imu)
        if self.clock is not None:
            values.update(clock_mode=self.clock.mode, clock_a=repr(self.clock.a),
                          clock_b=repr(self.clock.b), clock_residual_s=self.clock.residual_s,
                          clock_anchors=self.clock.anchors)
        if self._logged:
            level, message = DiagnosticStatus.ERROR, sorted(self._logged)[-1]
        elif self.clock is None:
            level, message = DiagnosticStatus.WARN, self._fit_error or 'no clock map yet'
        else:
            level, message = DiagnosticStatus.OK, 'ok'
        status = DiagnosticStatus(level=level, name='nav_bridge', message=message,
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
