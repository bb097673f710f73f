"""The low band of the two-band fusion: L = G_sigma * (M I) / (G_sigma * M) with horizontal wrap.

Low band.  L_i is computed at 1/s resolution (`low_band_scale` s, default 4, reduced to the largest
divisor of H and W not above it): the validity-masked layer and the mask are block-averaged (s x s),
blurred with sigma' = sqrt(sigma^2 - (s^2 - 1) / 4) / s (the s x s box and the bilinear upsampling
add (s^2 - 1)/12 and (s^2 - 1)/6 px^2 of variance), truncated at 3 sigma', on a copy padded
circularly by the kernel radius (vertical border reflect), and the numerator and denominator are
sampled bilinearly (horizontal wrap) at full resolution and divided where the denominator is
positive.  s = 1 is the direct full-resolution evaluation.  Since the weights only differ between
bands within F_wide / 2 of a seam (or where the fallback applies), P is computed as
sum_i w_i^narrow I_i + sum_i (w_i^wide - w_i^narrow) L_i, reading L_i only where the two differ.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
from numba import njit

from openpano_ros.core.formation.render.partial_warp import flag_runs

if TYPE_CHECKING:
    from openpano_ros.core.formation.render.fusion import FusionParams  # sigma, low_band_scale, truncate


def _effective_scale(requested: int, height: int, width: int) -> int:
    for scale in range(min(requested, height, width), 0, -1):
        if height % scale == 0 and width % scale == 0:
            return scale
    return 1


def _low_sigma(sigma: float, scale: int) -> float:
    return float(np.sqrt(max(sigma ** 2 - (scale ** 2 - 1) / 4.0, (sigma / 2) ** 2))) / scale


@njit(cache=True, error_model='numpy', fastmath=True, nogil=True)
def _block_average(image, valid, scale, pad, columns, out):
    """Padded column q of out (h, w + 2 pad, C + 1) = s x s block mean of (valid * image, valid) at
    low-resolution column (q - pad) mod w, for the columns q flagged in `columns`."""
    h = out.shape[0]
    w = out.shape[1] - 2 * pad
    channels = image.shape[2]
    inv = np.float32(1.0 / (scale * scale))
    acc = np.zeros(channels + 1, np.float32)
    for j in range(h):
        for q in range(out.shape[1]):
            if not columns[q]:
                continue
            k = (q - pad) % w
            if channels == 3:
                a0 = np.float32(0.0)
                a1 = np.float32(0.0)
                a2 = np.float32(0.0)
                a3 = np.float32(0.0)
                for y in range(j * scale, j * scale + scale):
                    for x in range(k * scale, k * scale + scale):
                        m = np.float32(valid[y, x])
                        a0 += m * np.float32(image[y, x, 0])
                        a1 += m * np.float32(image[y, x, 1])
                        a2 += m * np.float32(image[y, x, 2])
                        a3 += m
                out[j, q, 0] = a0 * inv
                out[j, q, 1] = a1 * inv
                out[j, q, 2] = a2 * inv
                out[j, q, 3] = a3 * inv
                continue
            for c in range(channels + 1):
                acc[c] = 0.0
            for y in range(j * scale, j * scale + scale):
                for x in range(k * scale, k * scale + scale):
                    m = np.float32(valid[y, x])
                    for c in range(channels):
                        acc[c] += m * image[y, x, c]
                    acc[channels] += m
            for c in range(channels + 1):
                out[j, q, c] = acc[c] * inv


def _sampling_tables(size_full: int, size_low: int, scale: int, wrap: bool, pad: int = 0):
    """Bilinear indices i0, i1 (into the padded low image) and fraction for every full-res index."""
    pos = (np.arange(size_full) + 0.5) / scale - 0.5
    i0 = np.floor(pos).astype(np.int64)
    frac = (pos - i0).astype(np.float64)
    i1 = i0 + 1
    if wrap:
        i0, i1 = np.mod(i0, size_low) + pad, np.mod(i1, size_low) + pad
    else:
        frac = np.where(i0 < 0, 0.0, np.where(i1 > size_low - 1, 1.0, frac))
        i0, i1 = np.clip(i0, 0, size_low - 1), np.clip(i1, 0, size_low - 1)
    return i0.astype(np.int32), i1.astype(np.int32), frac


@njit(cache=True, inline='always', nogil=True)
def sample_low(low, r0, r1, fy, c0, c1, fx, c):
    top = low[r0, c0, c] * (1.0 - fx) + low[r0, c1, c] * fx
    bottom = low[r1, c0, c] * (1.0 - fx) + low[r1, c1, c] * fx
    return top * (1.0 - fy) + bottom * fy


@njit(cache=True, error_model='numpy', nogil=True)
def _upsample_low(low, rows0, rows1, fy, cols0, cols1, fx, image, out):
    """Full-resolution L = num / den (num, den bilinear); the image itself where den == 0."""
    height, width, channels = out.shape
    for y in range(height):
        for x in range(width):
            den = sample_low(low, rows0[y], rows1[y], fy[y], cols0[x], cols1[x], fx[x], channels)
            for c in range(channels):
                if den > 1e-9:
                    out[y, x, c] = sample_low(low, rows0[y], rows1[y], fy[y], cols0[x], cols1[x],
                                               fx[x], c) / den
                else:
                    out[y, x, c] = image[y, x, c]


class LowBand:
    """Reduced-resolution numerator/denominator images with their buffers and sampling tables."""

    def __init__(self, height: int, width: int, channels: int, params: FusionParams) -> None:
        self.scale = _effective_scale(params.low_band_scale, height, width)
        self.h, self.w = height // self.scale, width // self.scale
        self.sigma = _low_sigma(params.sigma, self.scale)
        self.radius = max(1, int(np.ceil(params.truncate * self.sigma)))
        self.ksize = 2 * self.radius + 1
        self.pad = self.radius
        self.buffer = np.zeros((self.h, self.w + 2 * self.pad, channels + 1), np.float32)
        self.blurred = np.zeros_like(self.buffer)  # blurred runs of columns (`compute`)
        rows = _sampling_tables(height, self.h, self.scale, wrap=False)
        cols = _sampling_tables(width, self.w, self.scale, wrap=True, pad=self.pad)
        self.tables = (*rows, *cols)

    def compute(self, image: np.ndarray, valid: np.ndarray, columns: np.ndarray | None = None) -> np.ndarray:
        """Blurred (num, den) image (h, w + 2 pad, C + 1); only `columns` (padded) are refreshed, and
        the blur is evaluated on their runs: exact more than `pad` columns inside a run (where the
        fusion reads, `fusion._needed_low_columns`), stale or border-reflected nearer its ends."""
        if columns is None:
            columns = np.ones(self.buffer.shape[1], np.bool_)
        _block_average(image, valid, self.scale, self.pad, columns, self.buffer)
        if columns.all():
            return self._blur(self.buffer)
        for start, stop in flag_runs(columns, 2 * self.radius + 1):
            self.blurred[:, start:stop] = self._blur(np.ascontiguousarray(self.buffer[:, start:stop]))
        return self.blurred

    def _blur(self, source: np.ndarray) -> np.ndarray:
        if source.shape[2] <= 4:
            return cv2.GaussianBlur(source, (self.ksize, self.ksize), self.sigma, borderType=cv2.BORDER_REFLECT_101)
        planes = [cv2.GaussianBlur(np.ascontiguousarray(source[:, :, c]), (self.ksize, self.ksize), self.sigma,
                                   borderType=cv2.BORDER_REFLECT_101) for c in range(source.shape[2])]
        return np.stack(planes, axis=2)


def low_band(image: np.ndarray, valid: np.ndarray, params: FusionParams) -> np.ndarray:
    """Full-resolution low band L = G_sigma * (M I) / (G_sigma * M), float32 (H, W, C), evaluated
    the way the fusion does (at 1/low_band_scale resolution; scale 1 is the direct evaluation)."""
    image = np.ascontiguousarray(image)
    if image.ndim == 2:
        image = image[:, :, None]
    height, width = valid.shape
    sampler = LowBand(height, width, image.shape[2], params)
    low = sampler.compute(image, np.ascontiguousarray(valid, dtype=np.bool_))
    out = np.empty(image.shape, np.float32)
    _upsample_low(low, *sampler.tables, image, out)
    return out
