"""`openpano associate`: navigation state for every image group of a bag, written as CSV.

One row per complete image group (images sharing one header stamp on every camera topic):
group stamp (image clock, ns); pose status (ok, outside, gap, no_clock) and the FLU body pose in
the local ENU frame (m, quaternion x y z w); GNSS fix status (ok, no_fix, outside, gap), lat/lon
(deg), alt (m MSL), fix type, satellites, accuracies (m); the bracketing original navigation
stamps (navigation clock, ns) of the attitude, position and GNSS streams. Values that are not
associated are left empty.
"""
from __future__ import annotations

import argparse
import csv
import math
from collections import Counter

from openpano_ros.ros.bag_io import camchain_topics, read_group_stamps, read_imu
from openpano_ros.core.navigation.clock_map import CLOCK_MODES, ClockMap, fit_gyro_clock, make_clock_map
from openpano_ros.core.navigation.mavlink_records import NavRecords, read_log
from openpano_ros.core.navigation.pose_association import GroupNav, associate_groups

CSV_COLUMNS = ('group_stamp_ns', 'status', 'px', 'py', 'pz', 'qx', 'qy', 'qz', 'qw',
               'fix_status', 'lat', 'lon', 'alt', 'fix_type', 'satellites', 'h_acc', 'v_acc',
               'nav_stamp_prev_ns', 'nav_stamp_next_ns', 'pos_stamp_prev_ns', 'pos_stamp_next_ns',
               'gnss_stamp_prev_ns', 'gnss_stamp_next_ns')
_INT_GNSS = ('fix_type', 'satellites')


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``associate`` subcommand."""
    p = subparsers.add_parser('associate', help='associate MAVLink/GNSS records with image groups',
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--bag', required=True, help='rosbag2 folder (or ROS 1 bag) with the images')
    p.add_argument('--mavlink', required=True, help='MAVLink log: .tlog or ArduPilot .bin')
    p.add_argument('--out', required=True, help='output CSV path')
    p.add_argument('--calib', help='Kalibr camchain YAML: camera topics (default: all images)')
    p.add_argument('--clock', choices=CLOCK_MODES, default='direct',
                   help='navigation -> image clock: direct, fit (gyro, needs --imu-topic), fixed')
    p.add_argument('--clock-a', type=float, default=1.0, help='drift a for --clock fixed')
    p.add_argument('--clock-b', type=float, default=0.0, help='offset b (s) for --clock fixed')
    p.add_argument('--imu-topic', help='sensor_msgs/Imu topic on the image clock (--clock fit)')
    p.add_argument('--time-source', choices=('boot', 'host'), default='boot',
                   help='navigation stamps: message boot time (default) or tlog host stamps')
    p.add_argument('--max-gap', type=float, default=0.2, help='max navigation gap (s)')
    p.add_argument('--gnss-max-gap', type=float, default=1.0, help='max GNSS gap (s)')
    p.set_defaults(func=run)


def _clock(args: argparse.Namespace, records: NavRecords) -> ClockMap:
    if args.clock != 'fit':
        return make_clock_map(args.clock, args.clock_a, args.clock_b)
    if not args.imu_topic:
        raise ValueError('--clock fit needs --imu-topic (a gyro on the image clock)')
    if not len(records.gyro):
        raise ValueError(f'--clock fit: {args.mavlink} has no gyroscope messages')
    t_img, w_img = read_imu(args.bag, args.imu_topic)
    return fit_gyro_clock(records.gyro.t, records.gyro.values, t_img, w_img)


def _cell(value: object, integer: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ''
    if integer:
        return str(int(value))
    return repr(float(value)) if isinstance(value, float) else str(value)


def write_nav_csv(path: str, groups: list[GroupNav]) -> None:
    """One CSV row per group, columns :data:`CSV_COLUMNS`."""
    with open(path, 'w', newline='', encoding='utf-8') as f:
        out = csv.writer(f)
        out.writerow(CSV_COLUMNS)
        for g in groups:
            gnss = [_cell(g.gnss[k], k in _INT_GNSS) for k in CSV_COLUMNS[10:17]]
            out.writerow([g.stamp_ns, g.status, *map(_cell, g.position),
                          *map(_cell, g.orientation), g.fix_status, *gnss,
                          *map(_cell, (g.nav_stamp_prev_ns, g.nav_stamp_next_ns,
                                       g.pos_stamp_prev_ns, g.pos_stamp_next_ns,
                                       g.gnss_stamp_prev_ns, g.gnss_stamp_next_ns))])


def run(args: argparse.Namespace) -> int:
    """Read bag and log, associate, write the CSV, print a summary."""
    records = read_log(args.mavlink, args.time_source)
    topics = camchain_topics(args.calib) if args.calib else None
    groups = read_group_stamps(args.bag, topics)
    clock = _clock(args, records)
    nav = associate_groups(groups.stamps_ns, records, clock, args.max_gap, args.gnss_max_gap)
    write_nav_csv(args.out, nav)
    stats = records.stats
    print(f'{len(nav)} groups from {len(groups.topics)} camera topics '
          f'({groups.incomplete} incomplete skipped) -> {args.out}')
    print(clock.describe())
    print('pose:', dict(Counter(g.status for g in nav)),
          'fix:', dict(Counter(g.fix_status for g in nav)))
    print(f'{args.mavlink}: {stats.messages} messages, {stats.garbage_bytes} garbage bytes, '
          f'{stats.crc_errors} CRC errors, {stats.truncated} truncated')
    return 0
