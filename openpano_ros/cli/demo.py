"""`openpano demo`: the synthetic rig through the ROS 2 nodes, ERP PNGs out.

Brings up, over real rclpy / DDS: a camera_group process (the built-in synthetic rig, near scene,
a cached pre-rendered sequence played in a loop at 20 Hz; rendered on first use) -> a stitcher
process (the stitcher's default method) -> a subscriber in this process that writes every k-th
ERP and the coverage mask as PNG. After `--seconds` it prints the output rate, drop %, latency
(group stamp to ERP receipt) and where the images are. Works with any Kalibr camchain (`--calib`):
the synthetic scene is rendered through that rig.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.formation.methods import METHODS
from openpano_ros.core.pipeline.process_tuning import tune_for_large_frames
from openpano_ros.core.pipeline.settings import DEFAULT_METHOD
from openpano_ros.paths import default_calib


def register(subparsers) -> None:
    p = subparsers.add_parser('demo', help='synthetic rig -> camera_group -> stitcher -> ERP PNGs, over ROS 2',
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--seconds', type=float, default=10.0, help='how long to measure after the warm-up (s)')
    p.add_argument('--warmup', type=float, default=3.0, help='seconds after the first ERP before measuring')
    p.add_argument('--out', default='openpano_demo', help='output folder for the PNGs')
    p.add_argument('--every', type=int, default=10, help='write every k-th ERP')
    p.add_argument('--calib', default='', help='Kalibr camchain (default: the installed rig)')
    p.add_argument('--method', default=DEFAULT_METHOD, choices=tuple(METHODS),
                   help=f'formation method (default: {DEFAULT_METHOD})')
    p.add_argument('--groups', type=int, default=6, help='synthetic sequence length (rendered once, looped)')
    p.add_argument('--rate', type=float, default=20.0, help='camera group rate (Hz)')
    p.add_argument('--cache-dir', default='', help='synthetic cache (default: $OPENPANO_CACHE or ~/.cache)')
    p.add_argument('--erp-width', type=int, default=1280)
    p.add_argument('--erp-height', type=int, default=640)
    p.set_defaults(func=run)


def run(args) -> int:
    from openpano_ros.cli.typed import options_from
    from openpano_ros.evaluation.node_bench import GraphOptions, Probe, prepare_synthetic, run_graph
    from openpano_ros.ros.conversions import msg_to_image
    start = time.monotonic()
    method = args.method
    calib = args.calib or default_calib()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    every = max(1, args.every)
    for warning in tune_for_large_frames():
        print(f'openpano demo: warning: {warning}', file=sys.stderr, flush=True)
    print(f'openpano demo: synthetic rig of {calib}', flush=True)
    prepare_synthetic(calib, args.groups, args.cache_dir, log=lambda text: print(f'  {text}', flush=True))
    written: list[Path] = []

    def on_erp(erp, k: int) -> None:
        if k % every == 0:
            path = out / f'erp_{k:05d}.png'
            cv2.imwrite(str(path), cv2.cvtColor(msg_to_image(erp), cv2.COLOR_RGB2BGR))
            written.append(path)

    def on_coverage(msg) -> None:
        count = msg_to_image(msg)
        scale = 255 // max(1, int(count.max()))
        cv2.imwrite(str(out / 'coverage.png'), (count * scale).astype(np.uint8))
        written.append(out / 'coverage.png')

    print(f'  starting camera_group (synthetic, {args.rate:g} Hz) -> stitcher ({method}) -> PNG writer', flush=True)
    probe = Probe(on_erp=on_erp, on_coverage=on_coverage)
    try:
        result = run_graph(probe, options_from(GraphOptions, args), calib, method)
    finally:
        probe.close()
    erps = sorted(p for p in set(written) if p.name.startswith('erp_'))
    print(f'  output rate {result["output_rate_hz"]:.2f} Hz (input {result["input_rate_hz"]:.2f} Hz), '
          f'drop {result["drop_percent"]:.2f} % ({result["groups"] - result["erps"]} of {result["groups"]} groups), '
          f'latency median {result["latency_median_ms"]:.1f} ms, P95 {result["latency_p95_ms"]:.1f} ms')
    print(f'  {len(erps)} ERP PNGs{" and coverage.png" if (out / "coverage.png").exists() else ""} in '
          f'{out.resolve()}/ (total {time.monotonic() - start:.0f} s)')
    return 0 if erps else 1


if __name__ == '__main__':
    from openpano_ros.cli.main import main
    sys.exit(main(['demo', *sys.argv[1:]]))
