"""`openpano bench`: its flags (evaluation.bench.BenchOptions) and `--json`, the figures as JSON."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from openpano_ros.cli.typed import options_from
from openpano_ros.core.formation.methods import METHODS
from openpano_ros.core.pipeline.scheduler import JOB_RUNNERS
from openpano_ros.evaluation.baselines import BASELINES
from openpano_ros.evaluation.bench import BenchOptions, bench
from openpano_ros.sim import PHOTOMETRY

D = BenchOptions()


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser('bench', help='time the bank, every method and the paced pipeline')
    parser.add_argument('--calib', default=D.calib,
                        help='Kalibr camchain (default: the config\'s, else the installed rig)')
    parser.add_argument('--config', help='stitcher params file (every stitcher parameter; default: the table)')
    parser.add_argument('--methods', nargs='+', default=list(D.methods), choices=list(METHODS))
    parser.add_argument('--bag', default=D.bag, help='recorded bag as the camera input (camera topics from the '
                                                     'camchain; else the synthetic scene through the rig)')
    parser.add_argument('--scene', default=D.scene, choices=['near', 'far'])
    parser.add_argument('--photometric', default=D.photometric, choices=list(PHOTOMETRY),
                        help='synthetic camera gains, vignetting and noise (as camera_group publishes them)')
    parser.add_argument('--groups', type=int, default=D.groups, help='distinct input groups (cycled)')
    parser.add_argument('--renders', type=int, default=D.renders, help='unpaced groups per method')
    parser.add_argument('--paced', nargs='*', default=list(D.paced),
                        help='methods for the paced run (none to skip)')
    parser.add_argument('--rate', type=float, default=D.rate, help='paced input rate (Hz)')
    parser.add_argument('--radius-every', type=int, default=D.radius_every,
                        help='paced run: radius job every N groups (paper: 5)')
    parser.add_argument('--job-runners', nargs='+', default=list(D.job_runners), choices=list(JOB_RUNNERS),
                        help='where state jobs compute in the paced runs (each is run; the first also for '
                             'the unpaced latencies)')
    parser.add_argument('--warmup', type=float, default=D.warmup,
                        help='paced run: first seconds not scored (paper: 10)')
    parser.add_argument('--seconds', type=float, default=D.seconds, help='paced run length per method')
    parser.add_argument('--feather-renders', type=int, default=D.feather_renders,
                        help='Fixed Feather standalone renders')
    parser.add_argument('--baselines', nargs='*', default=list(D.baselines), choices=list(BASELINES),
                        help='external baselines timed in the same run (none to skip)')
    parser.add_argument('--baseline-renders', type=int, default=D.baseline_renders,
                        help='renders per external baseline')
    parser.add_argument('--sizes', nargs='*', default=list(D.sizes),
                        help='ERP sizes WxH for the scaling table (none to skip)')
    parser.add_argument('--size-renders', type=int, default=D.size_renders,
                        help='unpaced groups per method and size (halved above 1280x640)')
    parser.add_argument('--json', default='', help='write the figures as JSON to this file')
    parser.set_defaults(func=run)


def finite(value):
    """`value` with every NaN (a stage timed without CPU, a rate of one output) as None (JSON null)."""
    if isinstance(value, dict):
        return {key: finite(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return None if isinstance(value, float) and math.isnan(value) else value


def run(args: argparse.Namespace) -> int:
    figures = bench(options_from(BenchOptions, args))
    if args.json:
        Path(args.json).write_text(json.dumps(finite(figures), indent=2))
    return 0
