"""`openpano evaluate`: its flags (evaluation.evaluate.EvaluateOptions), the report written to `--out`
and printed."""
from __future__ import annotations

import argparse
from pathlib import Path

from openpano_ros.cli.typed import options_from
from openpano_ros.core.formation.methods import METHODS
from openpano_ros.evaluation.baselines import BASELINES
from openpano_ros.evaluation.evaluate import EvaluateOptions, evaluate, write_report
from openpano_ros.sim import CLOSE_SCENE_KINDS, PHOTOMETRY

D = EvaluateOptions()


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser('evaluate', help='compare the methods (and external baselines) on identical inputs')
    source = parser.add_mutually_exclusive_group()
    source.add_argument('--synthetic', choices=['near', 'far', *CLOSE_SCENE_KINDS], default=D.synthetic,
                        help='synthetic scene (default near)')
    source.add_argument('--bag', default=D.bag, help='recorded rosbag2 folder / ROS 1 bag (needs --calib)')
    parser.add_argument('--calib', default=D.calib, help='Kalibr camchain (default: the installed rig)')
    parser.add_argument('--out', default='openpano_eval', help='output folder for tables, figures and ERPs')
    parser.add_argument('--methods', nargs='+', default=list(D.methods), choices=list(METHODS))
    parser.add_argument('--baselines', nargs='*', default=D.baselines, choices=list(BASELINES),
                        help='also run external baselines (no names: all)')
    parser.add_argument('--groups', type=int, default=D.groups, help='groups to evaluate')
    parser.add_argument('--stride', type=int, default=D.stride, help='bag: use every stride-th group')
    parser.add_argument('--start', type=int, default=D.start, help='bag: skip this many groups first')
    parser.add_argument('--scale', type=float, default=D.scale,
                        help='image and ERP scale (default 0.5 synthetic, 1 bag; ERP 1280x640 at 1)')
    parser.add_argument('--warmup', type=int, default=D.warmup, help='unscored groups at the start')
    parser.add_argument('--photometric', default=D.photometric, choices=list(PHOTOMETRY),
                        help="synthetic: 'field' renders per-camera gains, vignetting and noise (default none)")
    parser.add_argument('--figure-frames', type=int, nargs='*', default=D.figure_frames,
                        help='group indices for overlay / seam figures (default: the last)')
    parser.add_argument('--no-ablation', action='store_true', help='skip the temporal-policy ablation')
    parser.add_argument('--no-poses', action='store_true',
                        help="synthetic: withhold the rig's poses (as a stitcher without navigation data)")
    parser.add_argument('--perturb-extrinsics', dest='perturb_extrinsics_deg', type=float,
                        default=D.perturb_extrinsics_deg, metavar='DEG',
                        help="stitch with every camera's extrinsic rotation turned DEG degrees about a random "
                             'axis (the images stay those of the true rig): a calibration slightly off')
    parser.add_argument('--perturb-seed', type=int, default=D.perturb_seed, help='seed of the turns\' axes')
    parser.add_argument('--trigger-offsets-ms', type=float, nargs='+', default=D.trigger_offsets_ms, metavar='MS',
                        help='synthetic: each camera triggered this long after the group stamp (cycled over the '
                             "cameras; default the scene's: walkers 0 5 15 20); the True columns trace the rig at "
                             'the stamp')
    parser.set_defaults(func=run)


def options(args: argparse.Namespace) -> EvaluateOptions:
    """The parsed `openpano evaluate` flags as evaluate's options."""
    return options_from(EvaluateOptions, args)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    evaluation = evaluate(options(args))
    sections = write_report(evaluation, out)
    print('\n\n'.join(sections))
    figures = len(list(out.glob(f'fig_*_{evaluation.name}*.png')))
    print(f'\nwritten to {out}/: {figures} figures, tables ' +
          ', '.join(p.name for p in sorted(out.glob(f'*_{evaluation.name}.md'))))
    return 0
