"""`openpano calib-check CAMCHAIN --epipolar-from BAG`: whether the camchain's extrinsics fit the
images. Per overlap, how far `depth`'s confident matches lie from the epipolar lines the camchain
predicts (the estimate's calibration check, DepthParams.calibration_tolerance_deg), the median
over `--epipolar-groups` complete groups spread evenly over the bag. An overlap beyond the
tolerance is one where the stitcher keeps the radius band instead of the depth.
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import cast

import numpy as np

from openpano_ros.cli.masks import read_groups
from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import GreyViews
from openpano_ros.core.formation.estimate.depth.numerics import depth_params
from openpano_ros.core.formation.methods.depth import depth_range
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, RADIUS_BANK_M, ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.settings import resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--epipolar-from', metavar='BAG', help="check the camchain's extrinsics on this rosbag2 "
                        "recording: how far the depth estimate's matches lie from the epipolar lines")
    parser.add_argument('--epipolar-groups', type=int, default=4,
                        help='complete groups read for --epipolar-from (default: %(default)s)')


def run(args: argparse.Namespace) -> int:
    if args.epipolar_groups < 1:
        raise ValueError(f'--epipolar-groups must be at least 1, got {args.epipolar_groups}')
    rig = load_camchain(args.camchain, body_frame=args.body_frame, log_warnings=False)
    settings = resolve({'calib': args.camchain, 'erp_width': args.width, 'erp_height': args.width // 2},
                       'calib-check')
    grid = ErpGrid(args.width, args.width // 2)
    bank = ProjectionBank(rig, grid, RADIUS_BANK_M)
    depth = DepthEstimator(rig, grid, bank.overlaps, depth_range(bank), depth_params(settings))
    kept, errors = read_groups(args.epipolar_from, rig,
                               lambda total: {int(n) for n in np.linspace(0, max(total - 1, 0), args.epipolar_groups)
                                              .round()}, args.sync_tolerance_s)
    if not kept:
        raise ValueError(f'bag {args.epipolar_from}: no complete group on the camchain\'s topics'
                         + (f'; {len(errors)} unusable messages, first: {errors[0]}' if errors else ''))
    # an absent camera's None is never read: the overlaps it belongs to skip that group
    views = [GreyViews(cast(Sequence[np.ndarray], images)) for images in kept.values()]
    tolerance = depth.params.calibration_tolerance_deg
    px_per_deg = depth.flow_grid.px_per_degree
    print(f'matches of the depth estimate against the epipolar lines of {args.camchain} '
          f'({len(kept)} groups of {args.epipolar_from}; tolerance {tolerance} deg):')
    off = 0
    for overlap in bank.overlaps:
        names = f'{rig.cameras[overlap.left].name} | {rig.cameras[overlap.right].name}'
        distances = [depth.measure(group, overlap, BASE_RADIUS_M).across_px for group in views
                     if group.images[overlap.left] is not None and group.images[overlap.right] is not None]
        if not distances:
            print(f'  overlap {overlap.index} ({names}): no group with both cameras')
            continue
        degrees = float(np.median(distances)) / px_per_deg
        verdict = 'ok' if degrees <= tolerance else 'OFF: the stitcher keeps the radius band here'
        off += degrees > tolerance
        print(f'  overlap {overlap.index} ({names}): median {degrees:.2f} deg from the epipolar lines, {verdict}')
    if off:
        print(f'warning: {off} overlaps beyond {tolerance} deg: recalibrate the extrinsics of those cameras')
    return 1 if args.strict and off else 0
