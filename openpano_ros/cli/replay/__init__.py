"""`openpano replay`: recorded camera groups in, panoramas out (rosbags; no ROS installation needed).

  openpano replay INPUT_BAG --calib CAMCHAIN --out OUTPUT_BAG [--config YAML] [--method NAME]
                  [--rate HZ | --fast] [--png-dir DIR] [--stats FILE.json] [--mavlink LOG]
                  [--export DIR] ...
  (also ``ros2 run openpano_ros replay ...``)

Input: a rosbag2 folder (sqlite3 or MCAP) or a ROS 1 ``.bag`` file. Camera topics are the
camchain's ``rostopic`` entries (``<topic>/compressed`` when the bag only has that), or
``--topics``; sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, bayer_*8) and
sensor_msgs/CompressedImage (JPEG / PNG). Other topics are ignored. A group is the set of images
with one header stamp on every camera topic (``--sync-tolerance`` for recorders that stamp each
camera separately); incomplete groups are counted and reported. A corrupt message or an
undecodable image is reported with its topic and stamp and its group skipped.

Modes:
  --fast (default)  every group, as fast as possible, no drops (dataset export)
  --rate HZ         the paper's controlled replay: groups arrive at HZ into the node's bounded
                    drop-oldest queue and one render thread works as live; drops, late outputs
                    and latency (group available -> ERP complete) as the node would see them

Output: a rosbag2 (``--storage mcap`` default, or sqlite3) with ``/pano/erp`` (sensor_msgs/Image
rgb8, the source group stamp as header stamp and bag time), ``/pano/erp/compressed``
(``--compressed``), ``/pano/sector{k}/image_raw`` + ``camera_info`` (``--sectors K``) and, with
``--mavlink``, ``/pano/nav/pose`` (PoseStamped, ENU) and ``/pano/nav/fix`` (NavSatFix) at the
group stamps. ``--png-dir`` writes ``<stamp_ns>.png`` (``--image-format jpg``); ``--export DIR``
writes the dataset layout (see openpano_ros.cli.export); ``--stats`` the statistics JSON.

``--video FILE.mp4`` also writes the 360-degree video (H.264 / H.265, spherical metadata V1 + V2),
FILE.csv (navigation per frame) and with ``--video-gpx`` FILE.gpx; ``--out`` is optional then.

INPUT_BAG may be a folder of bags: each is replayed in its own process (``--jobs``; ``--engine
ray``: one Ray task per bag, ``--address`` of a cluster), outputs go to ``OUTPUT_BAG/<bag name>``
(the statistics next to them as ``<bag name>.stats.json``, the job record as ``<bag
name>.job.json``; ``--resume`` skips the complete bags).
Ctrl-C stops cleanly: the output bag is closed (readable) with everything written so far.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from openpano_ros.cli.replay.batch import replay_folder
from openpano_ros.cli.replay.options import check_output_options, check_output_paths, resolve_settings
from openpano_ros.cli.replay.single import replay_bag
from openpano_ros.core.formation.methods import METHODS
from openpano_ros.ros import bag_io


def register(subparsers: argparse._SubParsersAction) -> None:
    from openpano_ros.cli.export import IMAGE_FORMATS
    p = subparsers.add_parser('replay', help='replay a bag of camera groups into panoramas (bag, PNGs, dataset)',
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('input', metavar='INPUT_BAG', help='rosbag2 folder, ROS 1 .bag, or a folder of bags')
    p.add_argument('--calib', help='Kalibr camchain YAML (default: the config\'s calib, else the installed rig)')
    p.add_argument('--out', metavar='OUTPUT_BAG',
                   help='output rosbag2 folder (must not exist); optional where --video, --export or --png-dir '
                   'is given')
    p.add_argument('--config', help='stitcher params file (stitcher: ros__parameters: ...); every stitcher '
                   'parameter is honoured, an unknown key is an error')
    p.add_argument('--method', choices=list(METHODS), help='formation method (default: config, else ours)')
    mode = p.add_mutually_exclusive_group()
    mode.add_argument('--rate', type=float, metavar='HZ', help='controlled replay at HZ (drops measured)')
    mode.add_argument('--fast', action='store_true', help='every group, as fast as possible (default)')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap', help='output bag storage')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='camera image topics in camera order')
    p.add_argument('--sync-tolerance', type=float, metavar='S', help='group stamp tolerance (s; default exact)')
    p.add_argument('--sync-buffer', type=int, metavar='N', help='pending stamps kept while grouping')
    p.add_argument('--erp-size', type=int, nargs=2, metavar=('W', 'H'), help='ERP size (px)')
    p.add_argument('--compressed', action='store_true', help='also write <erp topic>/compressed (JPEG)')
    p.add_argument('--sectors', type=int, metavar='K', help='also write K perspective sectors')
    p.add_argument('--png-dir', metavar='DIR', help='also write each ERP as DIR/<stamp_ns>.png')
    p.add_argument('--image-format', choices=IMAGE_FORMATS, default='png', help='format of --png-dir/--export images')
    p.add_argument('--image-quality', type=int, default=90, help='JPEG quality of --image-format jpg')
    p.add_argument('--export', metavar='DIR',
                   help='dataset layout: DIR/<sequence>/{erp,raw,calib,nav.csv,manifest.json}')
    p.add_argument('--export-raw', action='store_true', help='with --export: also the decoded camera views')
    p.add_argument('--stats', metavar='FILE', help='write the statistics JSON')
    p.add_argument('--max-groups', type=int, default=0, metavar='N', help='stop after N groups (0 = all)')
    p.add_argument('--sync-jobs', action='store_true',
                   help='--fast: wait for each state job (output independent of timing, slower)')
    p.add_argument('--progress', action='store_true', help='progress bar even when stderr is not a terminal')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--jobs', type=int, default=0, metavar='N',
                   help='folder of bags: parallel processes (default: CPUs)')
    p.add_argument('--power-sysfs', metavar='DIR',
                   help=f'INA3221 sysfs folder (default: {"/sys/bus/i2c/drivers/ina3221"} when present)')
    p.add_argument('--power-label', default='VDD_IN', help='INA3221 channel label to sample')
    from openpano_ros.cli.replay.video import CODECS, PRESETS, TIMINGS
    video = p.add_argument_group('360-degree video (--video, see openpano_ros.cli.replay.video)')
    video.add_argument('--video', nargs='?', const='', metavar='FILE.mp4',
                       help='also write an MP4 with spherical metadata, its frames\' navigation in FILE.csv; '
                       'bare with --export: DIR/<sequence>/pano.mp4; for a folder of bags: a folder of <bag name>.mp4')
    video.add_argument('--video-codec', choices=list(CODECS), default='h264', help='H.264 (default) or H.265')
    video.add_argument('--video-quality', type=int, metavar='CRF',
                       help='constant rate factor 0..51, lower is better (default: 18 for h264, 22 for h265)')
    video.add_argument('--video-bitrate', metavar='RATE', help='average bitrate (e.g. 8M) instead of a quality')
    video.add_argument('--video-preset', choices=PRESETS, default='medium', help='encoder speed / size trade-off')
    video.add_argument('--video-timing', choices=TIMINGS, default='cfr',
                       help='cfr: constant --video-fps, a dropped or missing group repeats the previous frame; '
                       'stamps: variable frame rate at the exact group stamps')
    video.add_argument('--video-fps', type=float, default=20.0, metavar='HZ', help='frame rate of --video-timing cfr')
    video.add_argument('--video-gpx', action='store_true', help='also FILE.gpx, a track of the GNSS fixes (--mavlink)')
    from openpano_ros.cli.replay.fleet import ENGINES
    fleet = p.add_argument_group('folder of bags (see openpano_ros.cli.replay.fleet)')
    fleet.add_argument('--engine', choices=ENGINES, default='local',
                       help='local: --jobs processes on this machine (default); ray: one Ray task per bag')
    fleet.add_argument('--address', metavar='ADDR',
                       help='--engine ray: the cluster to join (ray.init(address=...); default: a local instance)')
    fleet.add_argument('--resume', action='store_true',
                       help='skip the bags whose job record says complete (and those that failed on unchanged '
                       'input, unless --retry-failed); the partial outputs of an unfinished bag are removed first')
    fleet.add_argument('--retry-failed', action='store_true', help='with --resume: run the failed bags again')
    fleet.add_argument('--ray-cpus', type=int, metavar='N',
                       help='--engine ray without --address: CPUs of the local Ray instance (default: all)')
    fleet.add_argument('--task-cpus', type=float, metavar='N',
                       help='--engine ray: CPUs per bag (default: the render_threads setting)')
    fleet.add_argument('--task-memory', type=float, metavar='MB',
                       help='--engine ray: memory per bag (default: the estimate of fleet.memory_estimate_mb)')
    nav = p.add_argument_group('navigation (--mavlink, see openpano associate)')
    nav.add_argument('--mavlink', metavar='LOG',
                     help='MAVLink .tlog / ArduPilot .bin (for a folder of bags: a folder of <bag name>.tlog/.bin)')
    nav.add_argument('--imu-topic', help='sensor_msgs/Imu topic of the bag on the image clock (--clock fit)')
    from openpano_ros.cli.navigation import add_cli_options
    add_cli_options(nav)  # the navigation options table, shared with nav_bridge and associate
    p.set_defaults(func=run, quiet=False)


def run(args: argparse.Namespace) -> int:
    resolve_settings(args)  # a bad params file or option fails before any bag is opened
    check_output_options(args)
    check_output_paths(args)
    path = Path(args.input)
    if not path.exists():
        raise FileNotFoundError(f'bag not found: {path}')
    if path.is_dir() and not bag_io.is_bag(path):
        bags = bag_io.find_bags(path)
        if not bags:
            raise ValueError(f'{path} is neither a bag (metadata.yaml / .bag) nor a folder of bags')
        return replay_folder(args, bags)
    return replay_bag(args)
