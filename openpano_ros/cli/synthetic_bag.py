"""`openpano synthetic-bag`: its flags (evaluation.synthetic_bag.SyntheticBagOptions)."""
from __future__ import annotations

import argparse

from openpano_ros.cli.typed import options_from
from openpano_ros.evaluation import synthetic_bag
from openpano_ros.evaluation.synthetic_bag import SyntheticBagOptions, write_synthetic_bag
from openpano_ros.ros.conversions import OUTPUT_ENCODINGS
from openpano_ros.sim import SCENE_KINDS

D = SyntheticBagOptions()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser('synthetic-bag', help='write a raw camera bag of the synthetic scene through a camchain',
                              description=synthetic_bag.__doc__)
    p.add_argument('out', help='output rosbag2 folder (must not exist)')
    p.add_argument('--calib', required=True, help='Kalibr camchain (its rostopic entries name the topics)')
    p.add_argument('--scene', default=D.scene, choices=SCENE_KINDS)
    p.add_argument('--groups', type=int, default=D.groups, help='groups written')
    p.add_argument('--distinct', type=int, default=D.distinct, help='distinct groups rendered (cycled)')
    p.add_argument('--rate', type=float, default=D.rate, help='group rate of the stamps (Hz)')
    p.add_argument('--gains', type=float, nargs='+', default=list(D.gains),
                   help='per-camera exposure gains (cycled over the cameras)')
    p.add_argument('--noise', type=float, default=D.noise, help='sensor noise sigma (8-bit units)')
    p.add_argument('--encoding', default=D.encoding, choices=OUTPUT_ENCODINGS, help='Image encoding')
    p.add_argument('--storage', default=D.storage, choices=('mcap', 'sqlite3'))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    print(write_synthetic_bag(args.out, args.calib, options_from(SyntheticBagOptions, args)))
    return 0
