"""`openpano synthetic-bag`: a raw camera bag of the synthetic scene seen through any camchain, for
replay and benchmarks on a rig (model, resolution, topics, camera order) other than the built-in
one. `--distinct` groups are rendered (and cached) and cycled to `--groups`, stamped at `--rate`;
per-camera gains and sensor noise stand in for a real rig's exposure differences."""
from __future__ import annotations

import argparse

from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.ros.bag_writer import BagWriter
from openpano_ros.ros.cdr import serialize_image
from openpano_ros.ros.conversions import OUTPUT_ENCODINGS
from openpano_ros.ros.topics import camera_topics
from openpano_ros.sim import SCENE_KINDS, Photometric, SceneConfig, load_or_render_sequence

STAMP0_NS = 1_700_000_000_000_000_000


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser('synthetic-bag', help='write a raw camera bag of the synthetic scene through a camchain',
                              description=__doc__)
    p.add_argument('out', help='output rosbag2 folder (must not exist)')
    p.add_argument('--calib', required=True, help='Kalibr camchain (its rostopic entries name the topics)')
    p.add_argument('--scene', default='far', choices=SCENE_KINDS)
    p.add_argument('--groups', type=int, default=200, help='groups written')
    p.add_argument('--distinct', type=int, default=20, help='distinct groups rendered (cycled)')
    p.add_argument('--rate', type=float, default=20.0, help='group rate of the stamps (Hz)')
    p.add_argument('--gains', type=float, nargs='+', default=[0.85, 1.15, 0.92, 1.1],
                   help='per-camera exposure gains (cycled over the cameras)')
    p.add_argument('--noise', type=float, default=1.5, help='sensor noise sigma (8-bit units)')
    p.add_argument('--encoding', default='bgr8', choices=OUTPUT_ENCODINGS, help='Image encoding')
    p.add_argument('--storage', default='mcap', choices=('mcap', 'sqlite3'))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rig = load_camchain(args.calib)
    if args.groups < 1 or args.distinct < 1 or not args.rate > 0:
        raise ValueError('--groups and --distinct must be >= 1 and --rate > 0')
    gains = tuple(args.gains[i % len(args.gains)] for i in range(len(rig)))
    groups = load_or_render_sequence(rig, SceneConfig(kind=args.scene), min(args.distinct, args.groups),
                                     Photometric(gains=gains, noise_sigma=args.noise), rate_hz=args.rate)
    topics = camera_topics(rig, ())
    writer = BagWriter(args.out, args.storage)
    try:
        handles = [writer.add_topic(topic, 'sensor_msgs/msg/Image') for topic in topics]
        for k in range(args.groups):
            stamp = STAMP0_NS + round(k * 1e9 / args.rate)
            for i, (handle, image) in enumerate(zip(handles, groups[k % len(groups)].images)):
                writer.write(handle, stamp, serialize_image(image, stamp, f'cam{i}', args.encoding))
    finally:
        writer.close()
    size = groups[0].images[0].shape
    print(f'{args.out}: {args.groups} groups ({len(groups)} distinct) of {len(rig)} x {size[1]}x{size[0]} '
          f'{args.encoding} on {", ".join(topics)}; gains {", ".join(f"{g:g}" for g in gains)}')
    return 0
