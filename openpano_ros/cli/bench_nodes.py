"""`openpano bench-nodes`: its flags (evaluation.node_bench.NodeBenchOptions) and `--json`; run as
`python -m openpano_ros.cli.bench_nodes publish-bag BAG --calib C [--rate HZ] [--groups N]`, the
bag publisher process that bench-nodes --bag starts (evaluation.node_bench.publish_bag)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from openpano_ros.cli.typed import options_from
from openpano_ros.evaluation import node_bench
from openpano_ros.evaluation.node_bench import NodeBenchOptions, bench_nodes, publish_bag

D = NodeBenchOptions()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser('bench-nodes', help='node-level benchmark: camera_group -> stitcher -> subscriber '
                                                  'over DDS, per method',
                              description=node_bench.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--methods', nargs='+', default=list(D.methods), help='methods to run')
    p.add_argument('--seconds', type=float, default=D.seconds, help='measured seconds per method')
    p.add_argument('--warmup', type=float, default=D.warmup, help='seconds after the first ERP before measuring')
    p.add_argument('--rate', type=float, default=D.rate, help='camera group rate (Hz)')
    p.add_argument('--calib', default=D.calib, help='Kalibr camchain (default: the installed rig)')
    p.add_argument('--bag', default=D.bag, help='recorded bag published as the camera input (camera topics from the '
                                                'camchain) instead of the synthetic scene')
    p.add_argument('--groups', type=int, default=D.groups, help='synthetic sequence length, or bag groups (looped)')
    p.add_argument('--cache-dir', default=D.cache_dir, help='synthetic cache (default: $OPENPANO_CACHE or ~/.cache)')
    p.add_argument('--erp-width', type=int, default=D.erp_width)
    p.add_argument('--erp-height', type=int, default=D.erp_height)
    p.add_argument('--no-poses', action='store_true',
                   help="synthetic input: camera_group publishes no rig poses on the stitcher's pose_topic")
    p.add_argument('--stitcher-param', action='append', default=[], metavar='NAME:=VALUE',
                   help='extra stitcher parameter (repeatable)')
    p.add_argument('--slice-s', type=float, default=D.slice_s,
                   help='drops and median latency also per slice of this many seconds of the window (drift)')
    p.add_argument('--load', type=int, default=D.load, metavar='N',
                   help='N busy processes at normal priority compete for the CPU while the graph runs')
    p.add_argument('--json', default='', help='write the results as JSON to this file')
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    results = bench_nodes(options_from(NodeBenchOptions, args))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


def publish_bag_main(argv: list[str]) -> int:
    """The bag publisher process's command line."""
    parser = argparse.ArgumentParser(prog='bench_nodes publish-bag')
    parser.add_argument('bag')
    parser.add_argument('--calib', required=True)
    parser.add_argument('--rate', type=float, default=20.0)
    parser.add_argument('--groups', type=int, default=8)
    args = parser.parse_args(argv)
    return publish_bag(args.bag, args.calib, args.rate, args.groups)


if __name__ == '__main__':  # the bag publisher process of `openpano bench-nodes --bag`
    if sys.argv[1:2] != ['publish-bag']:
        sys.exit('usage: python -m openpano_ros.cli.bench_nodes publish-bag BAG ... (the bench is '
                 '`openpano bench-nodes`)')
    sys.exit(publish_bag_main(sys.argv[2:]))
