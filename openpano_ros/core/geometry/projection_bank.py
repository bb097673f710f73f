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
from concurrent.futures import ThreadPoolExecutor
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
_CHUNK_PIXELS = 1 << 16  # rays per projection step: its temporaries stay in the CPU caches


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
    np.savez(tmp, **arrays)  # pyright: ignore[reportArgumentType]  # numpy's stubs bind **arrays to allow_pickle
    os.replace(tmp, path)


class ProjectionBank:
    """All layers of a rig for an ERP grid and radius bank; building is vectorized numpy."""

    def __init__(self, rig: Rig, grid: ErpGrid = ErpGrid(), radii: tuple[float, ...] = RADIUS_BANK_M,
                 cache_dir: str | Path | None = None) -> None:
        if BASE_RADIUS_M not in radii:
            radii = tuple(sorted({*radii, BASE_RADIUS_M}))
        self.rig, self.grid, self.radii = rig, grid, tuple(float(r) for r in radii)
        self.cache_dir = Path(cache_dir) if cache_dir else None
        theta, phi = grid.angles(np.arange(grid.width), np.arange(grid.height))
        self._sin_theta, self._cos_theta = np.sin(theta), np.cos(theta)
        self._sin_phi, self._cos_phi = np.sin(phi), np.cos(phi)
        # a camera at the body origin sees the same directions at every radius: one table serves all
        sources = {(index, radius): (index, self.radii[0] if np.linalg.norm(camera.center_body) < 1e-9 else radius)
                   for index, camera in enumerate(rig.cameras) for radius in self.radii}
        unique = sorted(set(sources.values()))
        # NumPy releases the GIL inside its loops: one thread per core builds (or loads) layers
        with ThreadPoolExecutor(max(1, min(len(unique), len(os.sched_getaffinity(0))))) as pool:
            layers = dict(zip(unique, pool.map(lambda key: self._load_or_build(key[0], rig.cameras[key[0]], key[1]),
                                               unique)))
        self._layers: dict[tuple[int, float], Layer] = {key: layers[source] for key, source in sources.items()}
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
        return np.asarray(sum(self.layer(i, radius).valid.astype(np.uint8) for i in range(len(self.rig))))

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
        mapx = np.full((height, width), -10.0, np.float32)
        mapy = mapx.copy()
        weight = np.zeros((height, width), np.float32)
        valid = np.zeros((height, width), bool)
        rows = max(1, _CHUNK_PIXELS // width)
        for top in range(0, height, rows):
            block = slice(top, min(top + rows, height))
            seen, u, v, seen_weight, seen_valid = self._project_rows(camera, radius, block)
            for out, values in ((mapx, u), (mapy, v), (weight, seen_weight), (valid, seen_valid)):
                out[block].reshape(-1)[seen] = values
        mapx[~valid] = -10.0
        mapy[~valid] = -10.0
        if camera.mask is not None:
            ramp = BORDER_RAMP_FRACTION * min(camera.width, camera.height)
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

    def _project_rows(self, camera: Camera, radius: float, rows: slice
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Flat indices (within `rows`) of the ERP pixels inside the camera's field of view at
        `radius`, their pixel positions u, v, confidence weights and validity (the weights and
        positions of invalid pixels are meaningless); the rays outside are not projected."""
        cos_phi = self._cos_phi[rows, None]
        shape = (cos_phi.shape[0], self.grid.width)
        ray_x = (cos_phi * self._sin_theta).reshape(-1) * radius
        ray_y = np.broadcast_to(self._sin_phi[rows, None], shape).reshape(-1) * radius
        ray_z = (cos_phi * self._cos_theta).reshape(-1) * radius
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = camera.T_cam_body[:3, :3]
        t0, t1, t2 = camera.T_cam_body[:3, 3]
        x = ray_x * r00 + ray_y * r01 + ray_z * r02 + t0
        y = ray_x * r10 + ray_y * r11 + ray_z * r12 + t1
        z = ray_x * r20 + ray_y * r21 + ray_z * r22 + t2
        norm = np.sqrt(x * x + y * y + z * z)
        seen = np.flatnonzero(z >= camera.model.cos_half_fov * norm)  # the model rejects the others
        z, norm = z[seen], norm[seen]
        uv, valid = camera.model.project(np.stack([x[seen], y[seen], z], axis=-1))
        valid &= camera.model.in_image(uv)
        with np.errstate(invalid='ignore'):
            angle = np.arccos(np.clip(z / np.maximum(norm, 1e-12), -1.0, 1.0))
            weight = np.clip(1.0 - angle / np.radians(camera.model.fov_deg / 2), 0.0, 1.0)
            ramp = BORDER_RAMP_FRACTION * min(camera.width, camera.height)
            u, v = uv[:, 0], uv[:, 1]
            border = np.minimum(np.minimum(u, camera.width - 1 - u), np.minimum(v, camera.height - 1 - v)) + 0.5
            weight *= np.clip(border / ramp, 0.0, 1.0)
        return seen, u, v, weight, valid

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
            overlaps.append(Overlap(k, int(left), int(right), self.grid.column_of(float(centre))))
        return overlaps
