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

import numpy as np

from openpano_ros.core.overlap_bands import band_columns, scaled_px
from openpano_ros.core.projection_bank import Overlap


@dataclass(frozen=True)
class ExposureParams:
    band_half_width_px: float = 72.0  # at W = 1280
    smoothing: float = 0.5  # weight of a new estimate in the log-domain moving average
    min_pixels: int = 200  # per overlap, else the overlap is left out
    dark: int = 8
    saturated: int = 247
    max_log_gain: float = float(np.log(2.0))  # estimates are clipped to gains within x/÷ 2


def overlap_log_ratios(layers: Sequence[np.ndarray], valid: Sequence[np.ndarray], overlaps: Sequence[Overlap],
                       static_gains: np.ndarray, params: ExposureParams) -> list[np.ndarray | None]:
    """Per overlap, median log(I_left) - log(I_right) per channel (None with too few pixels)."""
    width = layers[0].shape[1]
    ratios: list[np.ndarray | None] = []
    for overlap in overlaps:
        columns = band_columns(overlap.centre_column, scaled_px(params.band_half_width_px, width), width)
        a = layers[overlap.left][:, columns].reshape(-1, static_gains.shape[1]).astype(np.float32)
        b = layers[overlap.right][:, columns].reshape(-1, static_gains.shape[1]).astype(np.float32)
        both = (valid[overlap.left][:, columns] & valid[overlap.right][:, columns]).reshape(-1)
        usable = both & (a.min(1) > params.dark) & (b.min(1) > params.dark) & \
            (a.max(1) < params.saturated) & (b.max(1) < params.saturated)
        if usable.sum() < params.min_pixels:
            ratios.append(None)
            continue
        log_a = np.log(a[usable] * static_gains[overlap.left])
        log_b = np.log(b[usable] * static_gains[overlap.right])
        ratios.append(np.median(log_a - log_b, axis=0))
    return ratios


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
    """Holds the smoothed gains; `update` feeds one estimate, `gains` is the correction to apply."""

    def __init__(self, n_cameras: int, channels: int = 3, static_gains: np.ndarray | None = None,
                 params: ExposureParams = ExposureParams()) -> None:
        self.params = params
        self.static = np.ones((n_cameras, channels)) if static_gains is None else \
            np.broadcast_to(np.asarray(static_gains, dtype=np.float64), (n_cameras, channels)).copy()
        self.log_gains = np.zeros((n_cameras, channels))
        self.updates = 0

    @property
    def gains(self) -> np.ndarray:
        """Multipliers (n_cameras, channels) for the raw layers."""
        return self.static * np.exp(-self.log_gains)

    def estimate(self, layers: Sequence[np.ndarray], valid: Sequence[np.ndarray],
                 overlaps: Sequence[Overlap]) -> np.ndarray | None:
        """Log gains measured on one group's base layers (None when not measurable)."""
        if layers[0].ndim == 2:
            layers = [layer[..., None] for layer in layers]
        ratios = overlap_log_ratios(layers, valid, overlaps, self.static, self.params)
        solution = solve_log_gains(ratios, overlaps, len(self.static), self.static.shape[1])
        return None if solution is None else np.clip(solution, -self.params.max_log_gain, self.params.max_log_gain)

    def update(self, log_gains: np.ndarray | None) -> None:
        """Log-domain moving average; the first estimate is taken as is."""
        if log_gains is None:
            return
        alpha = 1.0 if self.updates == 0 else self.params.smoothing
        self.log_gains = (1 - alpha) * self.log_gains + alpha * log_gains
        self.updates += 1
