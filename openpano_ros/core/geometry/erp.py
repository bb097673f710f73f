"""Equirectangular panorama (ERP) geometry in the body frame B (x right, y down, z forward).

Pixel (u, v), u = 0..W-1 columns, v = 0..H-1 rows:
    theta = 2 pi u / W - pi            longitude; u = W/2 looks forward (+z), u = 0 backward
    phi   = Phi (v / (H - 1) - 1/2)    elevation; v = 0 looks up (-y), v = H-1 down (+y)
    d     = [cos phi sin theta, sin phi, cos phi cos theta]
Longitude wraps: column W is column 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ErpGrid:
    """Output sampling of the panorama: W x H pixels spanning `vertical_span` radians."""

    width: int = 1280
    height: int = 640
    vertical_span: float = np.pi

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f'ERP size must be at least 2x2, got {self.width}x{self.height}')
        if not 0 < self.vertical_span <= np.pi:
            raise ValueError(f'vertical_span must be in (0, pi], got {self.vertical_span}')

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    @property
    def px_per_degree(self) -> float:
        """Columns per degree of longitude."""
        return self.width / 360.0

    def angles(self, u: np.ndarray | float, v: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Longitude theta and elevation phi (radians) of pixel coordinates."""
        theta = 2 * np.pi * np.asarray(u, dtype=np.float64) / self.width - np.pi
        phi = self.vertical_span * (np.asarray(v, dtype=np.float64) / (self.height - 1) - 0.5)
        return theta, phi

    def rays(self) -> np.ndarray:
        """Unit rays of every pixel, shape (H, W, 3), float64."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return angles_to_rays(*self.angles(u, v))

    def pixels(self, rays: np.ndarray) -> np.ndarray:
        """Continuous pixel coordinates (..., 2) of directions (..., 3); u in [0, W)."""
        theta, phi = rays_to_angles(rays)
        u = np.mod((theta + np.pi) * self.width / (2 * np.pi), self.width)
        v = (phi / self.vertical_span + 0.5) * (self.height - 1)
        return np.stack([u, v], axis=-1)

    def column_of(self, theta: float) -> float:
        """Continuous column of a longitude."""
        return float(np.mod((theta + np.pi) * self.width / (2 * np.pi), self.width))


def angles_to_rays(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    cos_phi = np.cos(phi)
    return np.stack([cos_phi * np.sin(theta), np.sin(phi), cos_phi * np.cos(theta)], axis=-1)


def rays_to_angles(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rays = np.asarray(rays, dtype=np.float64)
    if rays.shape[-1] != 3:
        raise ValueError(f'rays must have shape (..., 3), got {rays.shape}')
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    return np.arctan2(x, z), np.arctan2(y, np.hypot(x, z))


REFERENCE_WIDTH = 1280  # the paper's ERP width: pixel parameters are given at this width


def scaled_px(pixels: float, width: int) -> float:
    """A length given in pixels of a 1280-wide ERP, on an ERP `width` columns wide."""
    return pixels * width / REFERENCE_WIDTH


def rounded_column(column: float) -> int:
    """The ERP column an overlap centre (or any fractional column) rounds to, halves up."""
    return int(np.floor(column + 0.5))


def band_columns(centre_column: float, half_width: float, width: int) -> np.ndarray:
    """Columns round(c) - B .. round(c) + B (B = round(half_width)), increasing longitude, wrapped;
    (2B+1,) int64."""
    half = int(round(half_width))
    start = rounded_column(centre_column) - half
    return np.mod(np.arange(start, start + 2 * half + 1), width)


def wrapped_column_delta(a: np.ndarray | float, b: np.ndarray | float, width: int) -> np.ndarray:
    """Signed circular column displacement a - b on an ERP of `width` columns, in [-W/2, W/2)."""
    return np.mod(np.asarray(a, dtype=np.float64) - b + width / 2, width) - width / 2


def wrapped_pixel_distance(p: np.ndarray, q: np.ndarray, width: int) -> np.ndarray:
    """Euclidean distance of ERP pixel positions (..., 2) with horizontal wrap."""
    du = wrapped_column_delta(p[..., 0], q[..., 0], width)
    return np.hypot(du, p[..., 1] - q[..., 1])
