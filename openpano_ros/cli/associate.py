"""`openpano associate`: navigation state for every image group of a bag, written as CSV.

One row per complete image group (images sharing one header stamp on every camera topic):
group stamp (image clock, ns); pose status (ok, outside, gap, no_clock) and the FLU body pose in
the local ENU frame (m, quaternion x y z w); GNSS fix status (ok, no_fix, outside, gap), lat/lon
(deg), alt (m MSL), fix type, satellites, accuracies (m); the bracketing original navigation
stamps (navigation clock, ns) of the attitude, position and GNSS streams. Values that are not
associated are left empty.

Time (default --time-source auto): boot stamps mapped to the image clock by SYSTEM_TIME when it is
present and agrees with the tlog host stamps, else by a robust affine fit through the lower
envelope of the host-minus-boot differences (drift, offset, residual and record count printed).
--clock fit (gyro, with --imu-topic) or --clock fixed override it. Positions are checked against
--max-speed and --max-accel (core.navigation.mavlink_records.Plausibility). Every reader counter is
printed; the exit status is 1 (with the reason) when no group could be associated.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import Counter

from openpano_ros.cli.navigation import add_cli_options
from openpano_ros.core.navigation.clock_map import SessionClocks
from openpano_ros.core.navigation.mavlink_logs import read_log
from openpano_ros.core.navigation.mavlink_records import NavRecords, Plausibility
from openpano_ros.core.navigation.pose_association import OK, GroupNav, associate_groups
from openpano_ros.core.navigation.time_source import all_outside_message, clock_from_options
from openpano_ros.ros.bag_io import camchain_topics, read_group_stamps, read_imu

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
    p.add_argument('--imu-topic', help='sensor_msgs/Imu topic of the bag on the image clock (--clock fit)')
    add_cli_options(p)  # the navigation options table, shared with nav_bridge and replay
    p.set_defaults(func=run)


def plausibility_of(args: argparse.Namespace) -> Plausibility:
    return Plausibility(args.max_speed, args.max_accel)


def _image_imu(bag: str, clock: str, imu_topic: str | None):
    """The image-clock gyro of ``clock='fit'`` (None otherwise)."""
    if clock != 'fit':
        return None
    if not imu_topic:
        raise ValueError('--clock fit needs --imu-topic (a gyro on the image clock)')
    return read_imu(bag, imu_topic)


def load_navigation(log: str, bag: str, *, time_source: str = 'auto', clock: str = 'direct',
                    clock_a: float = 1.0, clock_b: float = 0.0, imu_topic: str | None = None,
                    plausibility: Plausibility = Plausibility()) -> tuple[NavRecords, SessionClocks]:
    """Read ``log`` and choose its clock maps; ``bag`` holds the ``imu_topic`` of ``clock='fit'``."""
    imu = _image_imu(bag, clock, imu_topic)
    records = read_log(log, time_source, plausibility)
    return records, clock_from_options(records, time_source=time_source, clock=clock,
                                       clock_a=clock_a, clock_b=clock_b, imu=imu, log=log)


def _cell(value: float | int | str | None, integer: bool = False) -> str:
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


def unassociated_reason(nav: list[GroupNav], records: NavRecords, clocks: SessionClocks) -> str | None:
    """Why no group got a pose or a fix (None when one did)."""
    if any(g.status == OK or g.fix_status == OK for g in nav):
        return None
    if not nav:
        return 'the bag has no complete image group'
    outside = all_outside_message(nav, records, clocks)
    return outside or f'statuses {dict(Counter(g.status for g in nav))}'


def run(args: argparse.Namespace) -> int:
    """Read bag and log, associate, write the CSV, print a summary; 1 when nothing associated."""
    topics = camchain_topics(args.calib) if args.calib else None
    groups = read_group_stamps(args.bag, topics)
    records, clocks = load_navigation(args.mavlink, args.bag, time_source=args.time_source,
                                      clock=args.clock, clock_a=args.clock_a, clock_b=args.clock_b,
                                      imu_topic=args.imu_topic, plausibility=plausibility_of(args))
    nav = associate_groups(groups.stamps_ns, records, clocks, args.max_gap, args.gnss_max_gap)
    write_nav_csv(args.out, nav)
    print(f'{len(nav)} groups from {len(groups.topics)} camera topics '
          f'({groups.incomplete} incomplete, {groups.corrupt} corrupt messages skipped) -> {args.out}')
    print(clocks.describe())
    print('pose:', dict(Counter(g.status for g in nav)),
          'fix:', dict(Counter(g.fix_status for g in nav)))
    print(f'{args.mavlink}: {records.stats.summary()} (sessions {records.sessions})')
    reason = unassociated_reason(nav, records, clocks)
    if reason is not None:
        print(f'openpano associate: no group associated: {reason}', file=sys.stderr)
        return 1
    return 0
