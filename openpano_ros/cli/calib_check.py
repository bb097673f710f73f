"""`openpano calib-check CAMCHAIN`: what the stitcher will make of a calibration.

Errors (a file that cannot be used, or a configuration over the memory limit) exit 2 with one line
naming the file, camera and key; the checks are the loader's and the nodes' (core.geometry.rig,
ros.topics), and the memory estimate is the stitcher's (core.pipeline.memory_model) for
`--width`, `--method` and `--memory-limit-mb`;
warnings (unseen ERP share, missing or narrow overlaps, T_cam_imu vs chain) are printed and
exit 1 with `--strict`. Flat fields (per-camera `vignetting` key) are listed with their fall-off at
the edge of the view. `--masks-from BAG` makes masks of the rig's body instead (cli.masks), and
`--epipolar-from BAG` checks the extrinsics against a recording's images (cli.epipolar).
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from openpano_ros.cli import epipolar, masks
from openpano_ros.core.formation.estimate.vignetting import flat_field_edge
from openpano_ros.core.formation.methods import METHODS
from openpano_ros.core.geometry.coverage import CoverageCheck
from openpano_ros.core.geometry.equidistant_fit import fit_equidistant
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import Rig, load_camchain
from openpano_ros.core.pipeline.memory_model import check_memory
from openpano_ros.core.pipeline.settings import DEFAULT_METHOD, resolve
from openpano_ros.ros.topics import camera_topics

# BGR colours for 0, 1, 2, 3 and 4+ cameras
COVERAGE_COLOURS = np.array([[0, 0, 0], [40, 40, 220], [40, 200, 230], [60, 190, 60], [200, 120, 40]], np.uint8)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser('calib-check', help='check a Kalibr camchain and write an ERP coverage map')
    parser.add_argument('camchain', help='Kalibr camchain YAML')
    parser.add_argument('--out', default='coverage.png', help='coverage PNG to write (default: %(default)s)')
    parser.add_argument('--width', type=int, default=1280, help='ERP width (height is width/2)')
    parser.add_argument('--body-frame', default='auto', choices=['auto', 'imu', 'cam0'])
    parser.add_argument('--method', default=DEFAULT_METHOD, choices=list(METHODS),
                        help='formation method of the memory estimate (default: %(default)s)')
    parser.add_argument('--memory-limit-mb', type=int, default=0,
                        help="the stitcher's memory_limit_mb (MiB; 0 = 80 %% of the memory available)")
    parser.add_argument('--strict', action='store_true', help='exit 1 when the calibration has warnings')
    masks.add_arguments(parser)
    epipolar.add_arguments(parser)
    parser.set_defaults(func=run)


def describe(rig: Rig) -> list[str]:
    """One line per camera: model, optical axis yaw/pitch in B, centre, IMU-vs-chain disagreement."""
    lines = [f'{rig.source}: {len(rig)} cameras, body frame from {rig.body_frame} '
             '(B: x right, y down, z forward; yaw > 0 to the right, pitch > 0 up)']
    for cam in rig.cameras:
        axis = cam.axis_body
        yaw = np.degrees(np.arctan2(axis[0], axis[2])) + 0.0
        pitch = np.degrees(np.arcsin(np.clip(-axis[1], -1, 1))) + 0.0
        centre = ', '.join(f'{c + 0.0:+.3f}' for c in np.round(cam.center_body, 3))
        model = f'{cam.model.kalibr_model}/{cam.model.kalibr_distortion}'
        line = (f'  {cam.name}: {model:18s} {cam.width}x{cam.height} fov {cam.model.fov_deg:.0f} deg  '
                f'axis yaw {yaw:+7.2f} pitch {pitch:+6.2f} deg  centre [{centre}] m')
        if cam.name in rig.imu_disagreement:
            rot, trans = rig.imu_disagreement[cam.name]
            line += f'  T_cam_imu vs chain {rot:.3f} deg / {trans * 100:.2f} cm'
        lines.append(line + (f'  topic {cam.rostopic}' if cam.rostopic else ''))
        if cam.model.kalibr_model != 'pinhole':
            fit = fit_equidistant(cam.model)
            lines.append(f'    CameraInfo: equidistant fit fx {fit.fx:.2f} fy {fit.fy:.2f} cx {fit.cx:.2f} '
                         f'cy {fit.cy:.2f} k {", ".join(f"{k:.6g}" for k in fit.k)}; reprojection error over '
                         f'0..{fit.max_angle_deg:.1f} deg: max {fit.max_px:.3f} px, RMS {fit.rms_px:.3f} px')
    return lines


def flat_fields(rig: Rig) -> list[str]:
    """One line per camera with a flat field: its file and the fall-off at the edge of its view."""
    return [f'  {cam.name}: flat field {cam.flat_field.path}, fall-off at the edge of the view '
            f'{100 * (1 - flat_field_edge(cam)):.1f} %' for cam in rig.cameras if cam.flat_field is not None]


def coverage_shares(coverage: np.ndarray) -> list[float]:
    """Share of ERP pixels seen by 0, 1, 2 and 3+ cameras."""
    return [float((coverage == k).mean()) for k in range(3)] + [float((coverage >= 3).mean())]


def _coverage(rig: Rig) -> CoverageCheck:
    if rig.coverage is None:  # load_camchain always checks it
        raise ValueError('the rig has no coverage check (not loaded from a camchain)')
    return rig.coverage


def coverage_image(bank: ProjectionBank, rig: Rig) -> np.ndarray:
    """Camera count colours with the ring overlaps' centre columns in white."""
    image = COVERAGE_COLOURS[np.minimum(bank.coverage(), 4)].copy()
    coverage = _coverage(rig)
    for overlap in coverage.overlaps:
        column = int(round(overlap.centre_column * bank.grid.width / coverage.width)) % bank.grid.width
        image[:, column] = 255
    return image


def run(args: argparse.Namespace) -> int:
    if args.masks_from:
        return masks.run(args)
    if args.epipolar_from:
        return epipolar.run(args)
    rig = load_camchain(args.camchain, body_frame=args.body_frame, log_warnings=False)  # printed below
    topics = camera_topics(rig)  # the nodes' rule: a clash with a default topic is an error too
    settings = resolve({'calib': args.camchain, 'body_frame': args.body_frame, 'method': args.method,
                        'erp_width': args.width, 'erp_height': args.width // 2,
                        'memory_limit_mb': args.memory_limit_mb}, 'calib-check')
    memory = check_memory(settings, rig)  # over the limit: refused here as the stitcher refuses it
    print('\n'.join(describe(rig)))
    if lines := flat_fields(rig):
        print('vignetting from flat fields (the estimate is not used for these cameras):\n' + '\n'.join(lines))
    print(f"image topics: {', '.join(topics)}")
    print(f'memory: {memory}')
    bank = ProjectionBank(rig, ErpGrid(args.width, args.width // 2), radii=(30.0,))
    shares = coverage_shares(bank.coverage())
    print('ERP pixels seen by 0 / 1 / 2 / 3+ cameras (30 m layer): '
          + ' / '.join(f'{100 * s:.1f} %' for s in shares))
    coverage = _coverage(rig)
    scale = args.width / coverage.width
    for index, overlap in enumerate(coverage.overlaps):
        print(f'  overlap {index}: {rig.cameras[overlap.left].name} | {rig.cameras[overlap.right].name} '
              f'at column {overlap.centre_column * scale:.1f}, {overlap.width_px * scale:.0f} px wide on the horizon')
    if not cv2.imwrite(args.out, coverage_image(bank, rig)):
        raise ValueError(f'cannot write {args.out}')
    print(f'coverage map written to {args.out} (black 0, red 1, yellow 2, green 3, blue 4+ cameras)')
    for warning in rig.warnings:
        print(f'warning: {warning}')
    return 1 if args.strict and rig.warnings else 0
