"""ERP projection bank: per camera and radius, cached remap tables, validity masks and weights.

For ERP ray d and radius r the body point r d is projected into camera i with its calibrated
transform and model. Tables are fixed-point `cv2.remap` maps built once (and optionally stored
on disk, keyed by a hash of calibration, ERP grid, radius and camera); they are read-only.
Confidence weights fall off linearly with the angle from the optical axis (zero at the field-of-
view limit), towards the image border and towards the edge of a camera's mask.
"""
from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import ErpGrid, rays_to_angles
from openpano_ros.core.geometry.rig import Camera, Rig

LOG = logging.getLogger(__name__)
RADIUS_BANK_M = (1.0, 2.0, 4.0, 12.0, 30.0)
BASE_RADIUS_M = 30.0
BORDER_RAMP_FRACTION = 0.03  # weight ramp at the image border, as a fraction of min(W, H)
_CACHE_VERSION = 1


@dataclass(frozen=True, eq=False)
class Layer:
    """One camera warped onto the ERP at one radius."""

    map1: np.ndarray  # (H, W, 2) int16, cv2.remap fixed-point integer part
    map2: np.ndarray  # (H, W) uint16, interpolation table index
    valid: np.ndarray  # (H, W) bool
    weight: np.ndarray  # (H, W) float32 confidence in [0, 1], 0 where invalid

    def warp(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR,
             dst: np.ndarray | None = None) -> np.ndarray:
        """Camera image -> ERP layer (zero outside the image), into `dst` when given."""
        return cv2.remap(image, self.map1, self.map2, interpolation, dst=dst, borderMode=cv2.BORDER_CONSTANT)


@dataclass(frozen=True)
class Overlap:
    """Adjacent cameras `left`, `right` (by increasing longitude) and their bisector column."""

    index: int
    left: int
    right: int
    centre_column: float


def _write_npz_atomic(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp.npz')
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


class ProjectionBank:
    """All layers of a rig for an ERP grid and radius bank; building is vectorized numpy."""

    def __init__(self, rig: Rig, grid: ErpGrid = ErpGrid(), radii: tuple[float, ...] = RADIUS_BANK_M,
                 cache_dir: str | Path | None = None) -> None:
        if BASE_RADIUS_M not in radii:
            radii = tuple(sorted({*radii, BASE_RADIUS_M}))
        self.rig, self.grid, self.radii = rig, grid, tuple(float(r) for r in radii)
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._rays = grid.rays().reshape(-1, 3)
        self._layers: dict[tuple[int, float], Layer] = {}
        for index, camera in enumerate(rig.cameras):
            # a camera at the body origin sees the same directions at every radius
            at_origin = np.linalg.norm(camera.center_body) < 1e-9
            first = None
            for radius in self.radii:
                layer = first if at_origin and first else self._load_or_build(index, camera, radius)
                first = first or layer
                self._layers[(index, radius)] = layer
        self._rays = None
        self.overlaps = self._ring_overlaps()

    def layer(self, camera_index: int, radius: float) -> Layer:
        try:
            return self._layers[(camera_index, float(radius))]
        except KeyError:
            raise KeyError(f'no layer for camera {camera_index} at radius {radius} m '
                           f'(bank radii {self.radii}, {len(self.rig)} cameras)') from None

    def base(self, camera_index: int) -> Layer:
        return self.layer(camera_index, BASE_RADIUS_M)

    def coverage(self, radius: float = BASE_RADIUS_M) -> np.ndarray:
        """Number of cameras seeing each ERP pixel, (H, W) uint8."""
        return sum(self.layer(i, radius).valid.astype(np.uint8) for i in range(len(self.rig)))

    def _cache_path(self, index: int, radius: float) -> Path | None:
        if self.cache_dir is None:
            return None
        key = f'{_CACHE_VERSION}|{self.rig.fingerprint}|{index}|{self.grid}|{radius:.6f}'
        return self.cache_dir / f'bank_{hashlib.sha256(key.encode()).hexdigest()[:24]}.npz'

    def _load_or_build(self, index: int, camera: Camera, radius: float) -> Layer:
        path = self._cache_path(index, radius)
        if path is not None and path.exists():
            try:
                with np.load(path) as data:
                    return Layer(data['map1'], data['map2'], data['valid'], data['weight'])
            except (OSError, ValueError, KeyError) as exc:
                LOG.warning('ignoring unreadable bank cache %s (%s)', path, exc)
        layer = self._build(camera, radius)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            _write_npz_atomic(path, map1=layer.map1, map2=layer.map2, valid=layer.valid, weight=layer.weight)
        return layer

    def _build(self, camera: Camera, radius: float) -> Layer:
        height, width = self.grid.shape
        rotation, translation = camera.T_cam_body[:3, :3], camera.T_cam_body[:3, 3]
        points = (self._rays * radius) @ rotation.T + translation
        uv, valid = camera.model.project(points)
        valid &= camera.model.in_image(uv)
        norm = np.linalg.norm(points, axis=1)
        angle = np.arccos(np.clip(points[:, 2] / np.maximum(norm, 1e-12), -1.0, 1.0))
        half_fov = np.radians(camera.model.fov_deg / 2)
        weight = np.clip(1.0 - angle / half_fov, 0.0, 1.0)
        ramp = BORDER_RAMP_FRACTION * min(camera.width, camera.height)
        u, v = uv[:, 0], uv[:, 1]
        border = np.minimum(np.minimum(u, camera.width - 1 - u), np.minimum(v, camera.height - 1 - v)) + 0.5
        weight *= np.clip(border / ramp, 0.0, 1.0)
        mapx = u.reshape(height, width).astype(np.float32)
        mapy = v.reshape(height, width).astype(np.float32)
        valid = valid.reshape(height, width)
        weight = weight.reshape(height, width).astype(np.float32)
        if camera.mask is not None:
            mask_distance = cv2.distanceTransform(camera.mask.astype(np.uint8), cv2.DIST_L2, 5)
            mask_weight = cv2.remap(np.clip(mask_distance / ramp, 0, 1).astype(np.float32), mapx, mapy,
                                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            valid &= mask_weight > 0
            weight *= mask_weight
        if camera.upside_down:
            mapx = camera.width - 1 - mapx
            mapy = camera.height - 1 - mapy
        mapx[~valid] = -10.0
        mapy[~valid] = -10.0
        weight[~valid] = 0.0
        map1, map2 = cv2.convertMaps(mapx, mapy, cv2.CV_16SC2)
        return Layer(map1, map2, valid, weight)

    def _ring_overlaps(self) -> list[Overlap]:
        """Adjacent pairs around the horizontal ring of optical axes, centred on the bisectors."""
        if len(self.rig) < 2:
            return []
        axes = np.array([cam.axis_body for cam in self.rig.cameras])
        azimuth, _ = rays_to_angles(axes)
        order = np.argsort(azimuth)
        overlaps = []
        for k, left in enumerate(order):
            right = order[(k + 1) % len(order)]
            span = np.mod(azimuth[right] - azimuth[left], 2 * np.pi)
            centre = azimuth[left] + span / 2
            overlaps.append(Overlap(k, int(left), int(right), self.grid.column_of(centre)))
        return overlaps
