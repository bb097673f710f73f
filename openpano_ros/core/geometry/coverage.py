"""What a rig leaves unseen or cannot seam, found before anything is rendered.

Checked at the 30 m layer, as the bank builds it (field of view, image bounds, masks):
- the share of the full 360 x 180 degree ERP (pixels of a 320 x 160 grid) seen by no camera;
- ring overlaps: adjacent cameras by the azimuth of their optical axes in B, as the stitcher
  pairs them. A pair whose axes face the same way (less than 1 degree apart in azimuth), or that
  has no common view at its bisector on the horizon, is no overlap. An overlap narrower on the
  horizon than the seam band (2 x 72 + 1 px at W = 1280, `erp.scaled_px`) is listed with a warning.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from openpano_ros.core.geometry.erp import ErpGrid, angles_to_rays, rays_to_angles, rounded_column, scaled_px

if TYPE_CHECKING:
    from openpano_ros.core.geometry.rig import Camera

CHECK_RADIUS_M = 30.0
COVERAGE_GRID = ErpGrid(320, 160)
MAX_UNSEEN_SHARE = 0.05
SEAM_HALF_BAND_PX = 72.0  # at W = 1280
MIN_AXIS_SEPARATION_DEG = 1.0


@dataclass(frozen=True)
class RingOverlap:
    """Adjacent cameras `left`, `right` (increasing azimuth) seen together around their bisector."""

    left: int
    right: int
    centre_column: float  # on an ERP `CoverageCheck.width` columns wide
    width_px: int  # contiguous columns around the bisector seen by both cameras on the horizon


@dataclass(frozen=True)
class CoverageCheck:
    unseen_share: float
    overlaps: tuple[RingOverlap, ...]
    width: int
    warnings: tuple[str, ...]


def seen_by(camera: Camera, rays: np.ndarray, radius: float = CHECK_RADIUS_M) -> np.ndarray:
    """Whether `camera` sees the body points radius * rays (..., 3): FOV, model, image and mask."""
    rotation, translation = camera.T_cam_body[:3, :3], camera.T_cam_body[:3, 3]
    uv, valid = camera.model.project(rays * radius @ rotation.T + translation)
    valid &= camera.model.in_image(uv)
    if camera.mask is not None:
        u = np.clip(np.rint(np.nan_to_num(uv[..., 0])), 0, camera.width - 1).astype(np.intp)
        v = np.clip(np.rint(np.nan_to_num(uv[..., 1])), 0, camera.height - 1).astype(np.intp)
        valid &= camera.mask[v, u]
    return valid


def _run_around(mask: np.ndarray, centre: int) -> int:
    """Length of the run of True in the circular `mask` that contains `centre` (0 when False)."""
    if not mask[centre]:
        return 0
    if mask.all():
        return mask.size
    rolled = np.roll(mask, -centre)
    right = int(np.argmin(rolled))
    left = int(np.argmin(rolled[::-1]))
    return right + left


def check_coverage(cameras: Sequence[Camera], where: str = '', width: int = 1280) -> CoverageCheck:
    """Unseen share, ring overlaps and their warnings (each a line naming `where` and the cameras)."""
    prefix = f'{where}: ' if where else ''
    warnings = []
    count = sum(seen_by(cam, COVERAGE_GRID.rays()).astype(np.int32) for cam in cameras)
    unseen = float(np.mean(count == 0))
    if unseen > MAX_UNSEEN_SHARE:
        warnings.append(f'{prefix}{100 * unseen:.1f} % of the ERP is seen by no camera '
                        f'(more than {100 * MAX_UNSEEN_SHARE:.0f} %; 30 m layer)')
    horizon_grid = ErpGrid(width, 2)
    horizon = angles_to_rays(*horizon_grid.angles(np.arange(width), np.full(width, 0.5)))
    on_horizon = [seen_by(cam, horizon) for cam in cameras]
    band_px = 2 * int(round(scaled_px(SEAM_HALF_BAND_PX, width))) + 1
    azimuth, _ = rays_to_angles(np.array([cam.T_cam_body[2, :3] for cam in cameras]))
    order = np.argsort(azimuth, kind='stable')
    overlaps = []
    for k in range(len(order) if len(order) > 1 else 0):
        left, right = int(order[k]), int(order[(k + 1) % len(order)])
        pair = f'{cameras[left].name} | {cameras[right].name}'
        span = float(np.mod(azimuth[right] - azimuth[left], 2 * np.pi))
        separation = float(np.degrees(min(span, 2 * np.pi - span)))
        if separation < MIN_AXIS_SEPARATION_DEG:
            warnings.append(f'{prefix}{pair}: optical axes face the same way around the ring ({separation:.2f} deg '
                            'apart in azimuth): no seam between them; not an overlap')
            continue
        centre_column = horizon_grid.column_of(azimuth[left] + span / 2)
        run = _run_around(on_horizon[left] & on_horizon[right], rounded_column(centre_column) % width)
        bisector = f'{np.degrees(azimuth[left] + span / 2 + np.pi) % 360 - 180:+.1f} deg'
        if run == 0:
            warnings.append(f'{prefix}{pair}: no common view at their bisector (azimuth {bisector}) on the '
                            'horizon; not an overlap')
            continue
        if run < band_px:
            warnings.append(f'{prefix}{pair}: overlap {run} px wide on the horizon at W = {width}, narrower than '
                            f'the seam band ({band_px} px)')
        overlaps.append(RingOverlap(left, right, centre_column, run))
    return CoverageCheck(unseen, tuple(overlaps), width, tuple(warnings))
