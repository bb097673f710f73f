"""Exposure compensation: per-camera RGB gains from robust log-intensity differences in the overlaps.

Model: camera i delivers g_i * s_i^-1 * radiance, where s_i is the static colour calibration
(known per-camera RGB factors) and g_i the unknown exposure gain. In each overlap band the
median of log(s_a I_a) - log(s_b I_b) over pixels both cameras see (neither dark nor saturated)
estimates log g_a - log g_b; least squares over all overlaps with sum_i log g_i = 0 gives the
log gains. Estimates are smoothed by a log-domain moving average; the correction applied to
camera i is s_i / g_i.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import Layer, Overlap, ProjectionBank


@dataclass(frozen=True)
class ExposureParams:
    band_half_width_px: float = 72.0  # at W = 1280
    smoothing: float = 0.5  # weight of a new estimate in the log-domain moving average
    min_pixels: int = 200  # per overlap, else the overlap is left out
    dark: int = 8
    saturated: int = 247
    max_log_gain: float = float(np.log(2.0))  # estimates are clipped to gains within x/÷ 2


LOG_LUT = np.log(np.maximum(np.arange(256), 1)).astype(np.float32)


def band_layers(bank: ProjectionBank, params: ExposureParams) -> list[tuple[Overlap, Layer, Layer]]:
    """Per overlap, the two cameras' 30 m layers cut to the overlap band (contiguous tables)."""
    width = bank.grid.width
    bands = []
    for overlap in bank.overlaps:
        cols = band_columns(overlap.centre_column, scaled_px(params.band_half_width_px, width), width)
        cut = [Layer(*(np.ascontiguousarray(a[:, cols]) for a in (b.map1, b.map2, b.valid, b.weight)))
               for b in (bank.base(overlap.left), bank.base(overlap.right))]
        bands.append((overlap, cut[0], cut[1]))
    return bands


def overlap_log_ratio(band_a: np.ndarray, band_b: np.ndarray, valid: np.ndarray, static_a: np.ndarray,
                      static_b: np.ndarray, params: ExposureParams) -> np.ndarray | None:
    """Median log(s_a I_a) - log(s_b I_b) per channel over usable band pixels (None if too few)."""
    low, high = (params.dark + 1,) * 3, (params.saturated - 1,) * 3
    usable = valid & (cv2.inRange(band_a, low, high) > 0) & (cv2.inRange(band_b, low, high) > 0)
    usable[1::2] = False  # every other row and column is plenty for a median
    usable[:, 1::2] = False
    if usable.sum() < params.min_pixels:
        return None
    diff = LOG_LUT[band_a[usable]] - LOG_LUT[band_b[usable]]
    return np.median(np.ascontiguousarray(diff.T), axis=1) + np.log(static_a) - np.log(static_b)


def solve_log_gains(ratios: Sequence[np.ndarray | None], overlaps: Sequence[Overlap], n_cameras: int,
                    channels: int) -> np.ndarray | None:
    """Least-squares log gains (n_cameras, channels) with zero mean; None if unconstrained."""
    rows, rhs = [], []
    for overlap, ratio in zip(overlaps, ratios):
        if ratio is None:
            continue
        row = np.zeros(n_cameras)
        row[overlap.left], row[overlap.right] = 1.0, -1.0
        rows.append(row)
        rhs.append(ratio)
    if not rows:
        return None
    system = np.vstack([*rows, np.ones(n_cameras)])
    target = np.vstack([*rhs, np.zeros(channels)])
    solution, _, rank, _ = np.linalg.lstsq(system, target, rcond=None)
    if rank < n_cameras:
        return None  # some camera is tied to no overlap
    return solution


class ExposureCompensator:
    """Holds the smoothed gains; `estimate` measures a group, `update` feeds it, `gains` is the correction."""

    def __init__(self, bank: ProjectionBank, static_gains: np.ndarray | Sequence[Sequence[float]] | None = None,
                 params: ExposureParams = ExposureParams()) -> None:
        n_cameras = len(bank.rig)
        self.params = params
        self.static = np.ones((n_cameras, 3)) if static_gains is None else \
            np.broadcast_to(np.asarray(static_gains, dtype=np.float64), (n_cameras, 3)).copy()
        self.bands = band_layers(bank, params)
        self.log_gains = np.zeros((n_cameras, 3))
        self.updates = 0

    @property
    def gains(self) -> np.ndarray:
        """Multipliers (n_cameras, 3) for the raw layers."""
        return self.static * np.exp(-self.log_gains)

    def estimate(self, images: Sequence[np.ndarray]) -> np.ndarray | None:
        """Log gains measured on one group's overlap bands (None when not measurable)."""
        ratios = []
        for overlap, left, right in self.bands:
            a, b = left.warp(images[overlap.left]), right.warp(images[overlap.right])
            if a.ndim == 2:
                a, b = cv2.cvtColor(a, cv2.COLOR_GRAY2RGB), cv2.cvtColor(b, cv2.COLOR_GRAY2RGB)
            ratios.append(overlap_log_ratio(a, b, left.valid & right.valid, self.static[overlap.left],
                                            self.static[overlap.right], self.params))
        solution = solve_log_gains(ratios, [o for o, _, _ in self.bands], len(self.static), 3)
        return None if solution is None else np.clip(solution, -self.params.max_log_gain, self.params.max_log_gain)

    def update(self, log_gains: np.ndarray | None) -> None:
        """Log-domain moving average; the first estimate is taken as is."""
        if log_gains is None:
            return
        alpha = 1.0 if self.updates == 0 else self.params.smoothing
        self.log_gains = (1 - alpha) * self.log_gains + alpha * log_gains
        self.updates += 1
