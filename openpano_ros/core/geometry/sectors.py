"""Perspective sectors: K pinhole views sampled from the ERP with cached remap tables (ROS-free).

View k looks at yaw_k = yaw0 + k * 360 / K degrees (positive yaw turns right, as in the rig's
`body_rpy_deg`; yaw 0 is the ERP centre column, i.e. B's +z) and `pitch_deg` (positive up).
A view's optical frame is B turned by its yaw and pitch (x right, y down, z along the view axis);
`fov_deg` is the horizontal field of view, pixels are square, the principal point is the centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import ErpGrid


@dataclass(frozen=True, eq=False)
class SectorView:
    index: int
    yaw_deg: float
    K: np.ndarray  # 3x3 intrinsics
    R_body_view: np.ndarray  # view-frame vectors -> B


def _rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """R_body_view: yaw about B's y (down) axis, then pitch about the view's x axis (up positive)."""
    y, p = np.radians([yaw_deg, pitch_deg])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return ry @ rx


class SectorSampler:
    """Built once per ERP grid; `render(erp)` returns the K views (uint8, same channels as the ERP)."""

    def __init__(self, grid: ErpGrid, count: int = 8, fov_deg: float = 90.0,
                 size: tuple[int, int] = (640, 480), yaw0_deg: float = 0.0, pitch_deg: float = 0.0) -> None:
        if count < 1:
            raise ValueError(f'sector count must be >= 1, got {count}')
        if not 0 < fov_deg < 180:
            raise ValueError(f'sector fov_deg must be in (0, 180), got {fov_deg}')
        width, height = int(size[0]), int(size[1])
        if width < 1 or height < 1:
            raise ValueError(f'sector size must be positive, got {size}')
        self.grid, self.size = grid, (width, height)
        f = (width / 2) / np.tan(np.radians(fov_deg) / 2)
        cx, cy = (width - 1) / 2, (height - 1) / 2
        self.K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        x, y = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        rays = np.stack([(x - cx) / f, (y - cy) / f, np.ones_like(x)], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        self.views: list[SectorView] = []
        self._maps: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
        for k in range(count):
            yaw = yaw0_deg + k * 360.0 / count
            rotation = _rotation(yaw, pitch_deg)
            uv = grid.pixels(rays @ rotation.T)
            mapx, mapy = uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)
            outside = (mapy < 0) | (mapy > grid.height - 1)
            map1, map2 = cv2.convertMaps(mapx, np.clip(mapy, 0, grid.height - 1), cv2.CV_16SC2)
            self._maps.append((map1, map2, np.flatnonzero(outside.ravel()) if outside.any() else None))
            self.views.append(SectorView(k, yaw, self.K, rotation))

    def __len__(self) -> int:
        return len(self.views)

    def render_one(self, erp: np.ndarray, index: int) -> np.ndarray:
        if erp.shape[:2] != self.grid.shape:
            raise ValueError(f'ERP is {erp.shape[1]}x{erp.shape[0]}, sampler built for '
                             f'{self.grid.width}x{self.grid.height}')
        map1, map2, outside = self._maps[index]
        # longitude wraps, hence BORDER_WRAP; rows outside the vertical span are blanked
        view = cv2.remap(erp, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        if outside is not None:
            view.reshape(-1, *view.shape[2:])[outside] = 0
        return view

    def render(self, erp: np.ndarray) -> list[np.ndarray]:
        return [self.render_one(erp, k) for k in range(len(self.views))]
