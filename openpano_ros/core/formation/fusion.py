"""Two-band seam fusion of ERP layers (paper Sec. IV-B, eq. two-band-blend).

    P = sum_i w_i^wide L_i + sum_i w_i^narrow H_i,
    L_i = G_sigma * (M_i I_i) / (G_sigma * M_i),  H_i = I_i - L_i,  sigma = 8 px, horizontal wrap.

Ownership.  Camera i owns, per row, the columns from the seam of the overlap where it is `right`
(inclusive) to the seam of the overlap where it is `left` (exclusive), circularly: a span
(start_i(y), length_i(y)).  An overlap without a path gets a straight seam at round(c_p).  When no
overlap has a path, or the overlaps do not form a ring (each camera once `left` and once `right`),
ownership falls back to the maximal confidence weight per pixel.

Feathers.  The raw weight of a camera is its ownership indicator convolved horizontally (with wrap)
by a continuous box of width F (16 px wide band, 3 px narrow band) sampled at pixel centres: a
linear ramp of width F centred on the pixel boundary in front of the seam column; the ramps of the
two cameras at a seam sum to one.  For seam spans this is evaluated analytically per pixel (exact
for spans longer than F); the confidence fallback filters the indicator maps with the sampled box.

Validity.  Raw weights are multiplied by the validity masks and renormalised per pixel.  Where no
camera with a positive raw weight is valid, the confidence weights (`Layer.weight`) times validity
take over, and where those are all zero, equal weights for the valid cameras.  So weights are zero
outside each camera's valid mask and sum to 1 wherever any camera is valid (0 where none is).

Low band.  L_i is computed at 1/s resolution (`low_band_scale` s, default 4, reduced to the largest
divisor of H and W not above it): the validity-masked layer and the mask are block-averaged (s x s),
blurred with sigma' = sqrt(sigma^2 - (s^2 - 1) / 4) / s (the s x s box and the bilinear upsampling
add (s^2 - 1)/12 and (s^2 - 1)/6 px^2 of variance), truncated at 3 sigma', on a copy padded
circularly by the kernel radius (vertical border reflect), and the numerator and denominator are
sampled bilinearly (horizontal wrap) at full resolution and divided where the denominator is
positive.  s = 1 is the direct full-resolution evaluation.  Since the weights only differ between
bands within F_wide / 2 of a seam (or where the fallback applies), P is computed as
sum_i w_i^narrow I_i + sum_i (w_i^wide - w_i^narrow) L_i, reading L_i only where the two differ.

Exposure gains g_i (scalar or RGB) multiply each layer before fusion: P(g I) = sum w^n g I +
sum (w^w - w^n) g L by linearity of L, applied per pixel inside the kernel (no extra pass).

The per-group path is one numba kernel over the ERP plus small per-camera low-band images; with
`threads` > 1 the low bands and row chunks of the kernel run in parallel (core.render_threads,
same result). One instance keeps its buffers, so it serves one caller at a time.
"""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numba import njit

from openpano_ros.core.geometry.erp import ErpGrid, rounded_column, scaled_px
from openpano_ros.core.formation.render_threads import parallel_map, row_chunks

ROW_CHUNKS_PER_THREAD = 4  # fusion row chunks per render thread (rows differ in cost)


@dataclass(frozen=True)
class FusionParams:
    """Frozen two-band settings of the paper (Sec. IV-B); lengths in pixels of a 1280-wide ERP (see
    `scaled_to`)."""

    sigma: float = 8.0  # low-pass G_sigma (px)
    wide_feather: float = 16.0  # low-band feather width (px)
    narrow_feather: float = 3.0  # high-band feather width (px)
    low_band_scale: int = 4  # low band computed at 1/scale resolution
    truncate: float = 3.0  # Gaussian support and circular padding, in sigmas

    def __post_init__(self) -> None:
        if self.sigma <= 0 or self.wide_feather <= 0 or self.narrow_feather <= 0:
            raise ValueError('sigma and feather widths must be positive')
        if self.low_band_scale < 1:
            raise ValueError('low_band_scale must be >= 1')

    def scaled_to(self, width: int) -> 'FusionParams':
        """The same angular settings on an ERP `width` columns wide: sigma, both feathers and the
        low-band reduction scale with the width."""
        return replace(self, sigma=scaled_px(self.sigma, width), wide_feather=scaled_px(self.wide_feather, width),
                       narrow_feather=scaled_px(self.narrow_feather, width),
                       low_band_scale=max(1, round(scaled_px(self.low_band_scale, width))))


# ---------------------------------------------------------------------------------------------
# ownership


def _seam_columns(seams, overlap) -> np.ndarray | None:
    if seams is None:
        return None
    if isinstance(seams, Mapping):
        path = seams.get(overlap.index)
    else:
        path = seams[overlap.index] if overlap.index < len(seams) else None
    if path is None:
        return None
    return np.asarray(getattr(path, 'columns', path))


def ring_neighbours(overlaps: Sequence, n_cameras: int) -> tuple[dict, dict] | None:
    """Per camera its overlap as `right` (where its span starts) and as `left` (where it ends), or
    None when the overlaps do not form a ring over all cameras (each camera once on each side)."""
    as_right = {o.right: o for o in overlaps}
    as_left = {o.left: o for o in overlaps}
    cameras = set(range(n_cameras))
    if len(overlaps) != n_cameras or set(as_left) != cameras or set(as_right) != cameras:
        return None
    return as_right, as_left


def ownership_spans(overlaps: Sequence, seams, n_cameras: int, height: int,
                    width: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Per camera and row the owned span (start (N, H) int32, length (N, H) int32), or None.

    None when no overlap has a seam or the overlaps do not form a ring over all cameras.
    `seams`: dict overlap index -> SeamPath (or (H,) columns), or a list indexed by overlap index.
    """
    ring = ring_neighbours(overlaps, n_cameras) if overlaps and seams is not None else None
    if ring is None:
        return None
    as_right, as_left = ring
    seam_of: dict[int, np.ndarray] = {}
    rounded: dict[int, int] = {}
    any_seam = False
    for overlap in overlaps:
        centre = rounded_column(overlap.centre_column) % width
        rounded[overlap.index] = centre
        columns = _seam_columns(seams, overlap)
        if columns is None:
            columns = np.full(height, centre, np.int64)
        else:
            any_seam = True
            if columns.shape != (height,):
                raise ValueError(f'seam of overlap {overlap.index} has shape {columns.shape}, '
                                 f'expected ({height},)')
        seam_of[overlap.index] = np.mod(columns.astype(np.int64), width)
    if not any_seam:
        return None
    starts = np.empty((n_cameras, height), np.int32)
    lengths = np.empty((n_cameras, height), np.int32)
    half = width // 2
    for camera in range(n_cameras):
        first, last = as_right[camera], as_left[camera]
        s_a, s_b = seam_of[first.index], seam_of[last.index]
        c_a, c_b = rounded[first.index], rounded[last.index]
        nominal = (c_b - c_a) % width or width
        shift_a = np.mod(s_a - c_a + half, width) - half
        shift_b = np.mod(s_b - c_b + half, width) - half
        starts[camera] = s_a
        lengths[camera] = np.clip(nominal + shift_b - shift_a, 0, width)
    return starts, lengths


def ownership_masks(overlaps: Sequence, seams, n_cameras: int, height: int, width: int) -> list[np.ndarray] | None:
    """Boolean ownership (H, W) per camera from the seams (vectorized), or None (see ownership_spans)."""
    spans = ownership_spans(overlaps, seams, n_cameras, height, width)
    if spans is None:
        return None
    starts, lengths = spans
    x = np.arange(width)
    return [np.mod(x[None, :] - starts[i][:, None], width) < lengths[i][:, None] for i in range(n_cameras)]


def _box_taps(feather: float) -> np.ndarray:
    """Continuous box of width F sampled at pixel centres: tap j = |[j-1/2, j+1/2] & [-F/2, F/2]| / F."""
    radius = int(np.ceil(feather / 2 - 0.5))
    j = np.arange(-radius, radius + 1)
    overlap = np.clip(np.minimum(j + 0.5, feather / 2) - np.maximum(j - 0.5, -feather / 2), 0, None)
    return (overlap / feather).astype(np.float32)


def wrapped_feather(mask: np.ndarray, feather: float) -> np.ndarray:
    """Horizontal box feather (width F, wrapped) of a (H, W) mask, float32."""
    taps = _box_taps(feather)
    radius = len(taps) // 2
    source = mask.astype(np.float32)
    width = source.shape[1]
    padded = source[:, np.mod(np.arange(-radius, width + radius), width)]
    out = cv2.filter2D(padded, cv2.CV_32F, taps[None, :], borderType=cv2.BORDER_REFLECT_101)
    return np.ascontiguousarray(out[:, radius:radius + width])


def _confidence_owner(valid_masks, fallback_weights) -> np.ndarray:
    scores = np.stack([np.where(v, w if w is not None else 1.0, -1.0).astype(np.float32)
                       for v, w in zip(valid_masks, fallback_weights)])
    owner = np.argmax(scores, axis=0)
    owner[scores.max(axis=0) < 0] = -1
    return owner


# ---------------------------------------------------------------------------------------------
# per-pixel weights (one rule for the weight maps and the fusion kernel)


@njit(cache=True, inline='always', nogil=True)
def _span_weight(t, length, width, feather):
    """Box-feathered indicator of a circular span [0, length) at offset t in [0, width)."""
    if length >= width:
        return 1.0
    if t < length:
        d = min(t + 0.5, length - t - 0.5)
        return min((0.5 * feather + d) / feather, 1.0)
    d = min(t - length + 0.5, width - t - 0.5)
    return max((0.5 * feather - d) / feather, 0.0)


@njit(cache=True, inline='always', nogil=True)
def _ramp(m, feather):
    """Feather weight of the camera right of a seam at signed offset m from the seam column."""
    return min(max((m + 0.5 + 0.5 * feather) / feather, 0.0), 1.0)


@njit(cache=True, inline='always', nogil=True)
def _fallback(y, x, valids, fallbacks, has_fallback, out):
    n = out.shape[0]
    total = 0.0
    if has_fallback:
        for i in range(n):
            out[i] = fallbacks[i][y, x] if valids[i][y, x] else 0.0
            total += out[i]
    if total <= 0.0:
        total = 0.0
        for i in range(n):
            out[i] = 1.0 if valids[i][y, x] else 0.0
            total += out[i]
    if total > 0.0:
        for i in range(n):
            out[i] /= total


@njit(cache=True, inline='always', nogil=True)
def _normalise_pair(y, x, valids, fallbacks, has_fallback, raw_narrow, raw_wide, w_narrow, w_wide):
    """Wide: raw * valid renormalised, else the fallback.  Narrow: the same with its own raw
    weights, else the wide weights (a valid camera with only wide support takes both bands),
    else the fallback."""
    n = raw_wide.shape[0]
    total_w = 0.0
    total_n = 0.0
    for i in range(n):
        v = valids[i][y, x]
        w_wide[i] = raw_wide[i] if v else 0.0
        w_narrow[i] = raw_narrow[i] if v else 0.0
        total_w += w_wide[i]
        total_n += w_narrow[i]
    if total_w > 0.0:
        for i in range(n):
            w_wide[i] /= total_w
    else:
        _fallback(y, x, valids, fallbacks, has_fallback, w_wide)
    if total_n > 0.0:
        for i in range(n):
            w_narrow[i] /= total_n
    else:
        for i in range(n):
            w_narrow[i] = w_wide[i]


# ---------------------------------------------------------------------------------------------
# low band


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
def _sample_low(low, r0, r1, fy, c0, c1, fx, c):
    top = low[r0, c0, c] * (1.0 - fx) + low[r0, c1, c] * fx
    bottom = low[r1, c0, c] * (1.0 - fx) + low[r1, c1, c] * fx
    return top * (1.0 - fy) + bottom * fy


@njit(cache=True, error_model='numpy', nogil=True)
def _upsample_low(low, rows0, rows1, fy, cols0, cols1, fx, image, out):
    """Full-resolution L = num / den (num, den bilinear); the image itself where den == 0."""
    height, width, channels = out.shape
    for y in range(height):
        for x in range(width):
            den = _sample_low(low, rows0[y], rows1[y], fy[y], cols0[x], cols1[x], fx[x], channels)
            for c in range(channels):
                if den > 1e-9:
                    out[y, x, c] = _sample_low(low, rows0[y], rows1[y], fy[y], cols0[x], cols1[x],
                                               fx[x], c) / den
                else:
                    out[y, x, c] = image[y, x, c]


class _LowBand:
    """Reduced-resolution numerator/denominator images with their buffers and sampling tables."""

    def __init__(self, height: int, width: int, channels: int, params: FusionParams) -> None:
        self.scale = _effective_scale(params.low_band_scale, height, width)
        self.h, self.w = height // self.scale, width // self.scale
        self.sigma = _low_sigma(params.sigma, self.scale)
        self.radius = max(1, int(np.ceil(params.truncate * self.sigma)))
        self.ksize = 2 * self.radius + 1
        self.pad = self.radius
        self.buffer = np.zeros((self.h, self.w + 2 * self.pad, channels + 1), np.float32)
        rows = _sampling_tables(height, self.h, self.scale, wrap=False)
        cols = _sampling_tables(width, self.w, self.scale, wrap=True, pad=self.pad)
        self.tables = (*rows, *cols)

    def compute(self, image: np.ndarray, valid: np.ndarray, columns: np.ndarray | None = None) -> np.ndarray:
        """Blurred (num, den) image (h, w + 2 pad, C + 1); only `columns` (padded) are refreshed."""
        if columns is None:
            columns = np.ones(self.buffer.shape[1], np.bool_)
        _block_average(image, valid, self.scale, self.pad, columns, self.buffer)
        channels = self.buffer.shape[2]
        if channels <= 4:
            return cv2.GaussianBlur(self.buffer, (self.ksize, self.ksize), self.sigma,
                                    borderType=cv2.BORDER_REFLECT_101)
        planes = [cv2.GaussianBlur(np.ascontiguousarray(self.buffer[:, :, c]), (self.ksize, self.ksize),
                                   self.sigma, borderType=cv2.BORDER_REFLECT_101) for c in range(channels)]
        return np.stack(planes, axis=2)


def low_band(image: np.ndarray, valid: np.ndarray, params: FusionParams = FusionParams()) -> np.ndarray:
    """Full-resolution low band L = G_sigma * (M I) / (G_sigma * M), float32 (H, W, C), evaluated
    the way the fusion does (at 1/low_band_scale resolution; scale 1 is the direct evaluation)."""
    image = np.ascontiguousarray(image)
    if image.ndim == 2:
        image = image[:, :, None]
    height, width = valid.shape
    sampler = _LowBand(height, width, image.shape[2], params)
    low = sampler.compute(image, np.ascontiguousarray(valid, dtype=np.bool_))
    out = np.empty(image.shape, np.float32)
    _upsample_low(low, *sampler.tables, image, out)
    return out


# ---------------------------------------------------------------------------------------------
# fusion kernel


@njit(cache=True, inline='always', nogil=True)
def _store(value):
    v = value + 0.5
    if v < 0.0:
        v = 0.0
    elif v > 255.0:
        v = 255.0
    return np.uint8(v)


@njit(cache=True, inline='always', nogil=True)
def _scaled_copy(image, y, gain, out, start, stop):
    """out[y, start:stop] = clip(round(gain * image[y, start:stop])) for (H, W, C) uint8 images."""
    channels = image.shape[2]
    src = image[y].ravel()
    dst = out[y].ravel()
    top = np.float32(255.0)
    half = np.float32(0.5)
    if channels == 3:
        g0, g1, g2 = np.float32(gain[0]), np.float32(gain[1]), np.float32(gain[2])
        for x in range(start, stop):
            dst[3 * x] = np.uint8(min(np.float32(src[3 * x]) * g0 + half, top))
            dst[3 * x + 1] = np.uint8(min(np.float32(src[3 * x + 1]) * g1 + half, top))
            dst[3 * x + 2] = np.uint8(min(np.float32(src[3 * x + 2]) * g2 + half, top))
    else:
        for x in range(start, stop):
            for c in range(channels):
                dst[channels * x + c] = np.uint8(min(np.float32(src[channels * x + c]) * np.float32(gain[c])
                                                     + half, top))


@njit(cache=True, inline='always', nogil=True)
def _low_value(low, r0, r1, wy, c0, c1, wx, c, den, fallback):
    if den > 1e-9:
        return _sample_low(low, r0, r1, wy, c0, c1, wx, c) / den
    return fallback


@njit(cache=True, inline='always', nogil=True)
def _pair_pixel(y, x, layer_a, layer_b, low_a, low_b, gain_a, gain_b, wn_a, wn_b, dw_a, dw_b, r0, r1, wy,
                c0, c1, wx, out):
    """Two-camera seam pixel: sum over a, b of g (wn I + dw L)."""
    channels = out.shape[2]
    den_a = _sample_low(low_a, r0, r1, wy, c0, c1, wx, channels)
    den_b = _sample_low(low_b, r0, r1, wy, c0, c1, wx, channels)
    for c in range(channels):
        ia = np.float64(layer_a[y, x, c])
        ib = np.float64(layer_b[y, x, c])
        value = gain_a[c] * (wn_a * ia + dw_a * _low_value(low_a, r0, r1, wy, c0, c1, wx, c, den_a, ia)) \
            + gain_b[c] * (wn_b * ib + dw_b * _low_value(low_b, r0, r1, wy, c0, c1, wx, c, den_b, ib))
        out[y, x, c] = _store(value)


@njit(cache=True, inline='always', nogil=True)
def _add_camera(y, x, i, wn, dw, layers, lows, gains, r0, r1, wy, c0, c1, wx, acc):
    """acc += g_i (wn I_i + dw L_i) at (y, x)."""
    channels = acc.shape[0]
    if dw != 0.0:
        layer = layers[i]
        low = lows[i]
        den = _sample_low(low, r0, r1, wy, c0, c1, wx, channels)
        for c in range(channels):
            value = np.float64(layer[y, x, c])
            band = value
            if den > 1e-9:
                band = _sample_low(low, r0, r1, wy, c0, c1, wx, c) / den
            acc[c] += gains[i, c] * (wn * value + dw * band)
    elif wn != 0.0:
        layer = layers[i]
        for c in range(channels):
            acc[c] += gains[i, c] * wn * layer[y, x, c]


@njit(cache=True, inline='always', nogil=True)
def _emit(y, x, w_narrow, w_wide, layers, lows, gains, rows0, rows1, fy, cols0, cols1, fx, acc, out,
          write_weights, weights_out):
    n = w_narrow.shape[0]
    for c in range(acc.shape[0]):
        acc[c] = 0.0
    for i in range(n):
        if w_narrow[i] != 0.0 or w_wide[i] != 0.0:
            _add_camera(y, x, i, w_narrow[i], w_wide[i] - w_narrow[i], layers, lows, gains, rows0[y], rows1[y],
                        fy[y], cols0[x], cols1[x], fx[x], acc)
    for c in range(acc.shape[0]):
        out[y, x, c] = _store(acc[c])
    if write_weights:
        for i in range(n):
            weights_out[0, i, y, x] = w_wide[i]
            weights_out[1, i, y, x] = w_narrow[i]


@njit(cache=True, nogil=True)
def _structured_rows(starts, lengths, prev_of, radius, width, out):
    """Rows whose spans chain around the ring, sum to W and each hold two full feather zones."""
    n, height = starts.shape
    for y in range(height):
        ok = True
        total = 0
        for i in range(n):
            p = prev_of[i]
            total += lengths[i, y]
            if lengths[i, y] < 2 * radius or (starts[p, y] + lengths[p, y]) % width != starts[i, y]:
                ok = False
        out[y] = ok and total == width


@njit(cache=True, fastmath=True, nogil=True)
def _interior_kernel(layers, gains, starts, lengths, radius, structured_rows, y0, y1, out):
    """Span interiors of structured rows y0 .. y1 - 1: out = g_b I_b (validity is fixed up by
    _fuse_kernel)."""
    n = starts.shape[0]
    width = out.shape[1]
    for y in range(y0, y1):
        if not structured_rows[y]:
            continue
        for b in range(n):
            first = starts[b, y] + radius
            if first >= width:
                first -= width
            stop = first + lengths[b, y] - 2 * radius
            _scaled_copy(layers[b], y, gains[b], out, first, min(stop, width))
            if stop > width:
                _scaled_copy(layers[b], y, gains[b], out, 0, stop - width)


@njit(cache=True, error_model='numpy', nogil=True)
def _fuse_kernel(layers, valids, fallbacks, has_fallback, use_spans, starts, lengths, prev_of,
                 raw_wide_maps, raw_narrow_maps, owner, wide_feather, narrow_feather, radius, gains, lows,
                 rows0, rows1, fy, cols0, cols1, fx, structured_rows, y0, y1, out, write_weights, weights_out):
    """Every pixel of rows y0 .. y1 - 1 outside the span interiors _interior_kernel wrote."""
    width, channels = out.shape[1], out.shape[2]
    n = gains.shape[0]
    raw_n = np.zeros(n)
    raw_w = np.zeros(n)
    w_narrow = np.zeros(n)
    w_wide = np.zeros(n)
    acc = np.zeros(channels)
    for y in range(y0, y1):
        structured = use_spans and structured_rows[y]
        if structured:
            for b in range(n):
                a = prev_of[b]
                s = starts[b, y]
                valid_a = valids[a]
                valid_b = valids[b]
                layer_a = layers[a]
                layer_b = layers[b]
                low_a = lows[a]
                low_b = lows[b]
                # feather zone around the seam s (columns s - R .. s + R - 1): cameras a | b
                for m in range(-radius, radius):
                    x = s + m
                    if x < 0:
                        x += width
                    elif x >= width:
                        x -= width
                    va = valid_a[y, x]
                    vb = valid_b[y, x]
                    if va and vb:
                        nb = _ramp(m, narrow_feather)
                        wb = _ramp(m, wide_feather)
                        _pair_pixel(y, x, layer_a, layer_b, low_a, low_b, gains[a], gains[b], 1.0 - nb, nb,
                                    (1.0 - wb) - (1.0 - nb), wb - nb, rows0[y], rows1[y], fy[y], cols0[x],
                                    cols1[x], fx[x], out)
                        if write_weights:
                            for i in range(n):
                                weights_out[0, i, y, x] = 0.0
                                weights_out[1, i, y, x] = 0.0
                            weights_out[0, a, y, x] = 1.0 - wb
                            weights_out[0, b, y, x] = wb
                            weights_out[1, a, y, x] = 1.0 - nb
                            weights_out[1, b, y, x] = nb
                        continue
                    for i in range(n):
                        w_wide[i] = 0.0
                    if va:
                        w_wide[a] = 1.0
                    elif vb:
                        w_wide[b] = 1.0
                    else:
                        _fallback(y, x, valids, fallbacks, has_fallback, w_wide)
                    _emit(y, x, w_wide, w_wide, layers, lows, gains, rows0, rows1, fy, cols0, cols1, fx,
                          acc, out, write_weights, weights_out)
                # interior of b's span: b alone where valid (branch-free run, then the gaps)
                first = s + radius
                if first >= width:
                    first -= width
                count = lengths[b, y] - 2 * radius
                runs = ((first, min(first + count, width)), (0, max(first + count - width, 0)))
                for run in runs:  # the valid pixels were written by _interior_kernel
                    for x in range(run[0], run[1]):
                        if not valid_b[y, x]:
                            _fallback(y, x, valids, fallbacks, has_fallback, w_wide)
                            _emit(y, x, w_wide, w_wide, layers, lows, gains, rows0, rows1, fy, cols0, cols1,
                                  fx, acc, out, write_weights, weights_out)
                        elif write_weights:
                            for i in range(n):
                                weights_out[0, i, y, x] = 0.0
                                weights_out[1, i, y, x] = 0.0
                            weights_out[0, b, y, x] = 1.0
                            weights_out[1, b, y, x] = 1.0
            continue
        for x in range(width):  # general pixel rule
            if use_spans:
                for i in range(n):
                    t = x - starts[i, y]
                    if t < 0:
                        t += width
                    raw_n[i] = _span_weight(t, lengths[i, y], width, narrow_feather)
                    raw_w[i] = _span_weight(t, lengths[i, y], width, wide_feather)
            else:
                o = owner[y, x]
                if o >= 0 and raw_wide_maps[o, y, x] >= 1.0 - 1e-6 and valids[o][y, x]:
                    for i in range(n):
                        w_narrow[i] = 0.0
                    w_narrow[o] = 1.0
                    _emit(y, x, w_narrow, w_narrow, layers, lows, gains, rows0, rows1, fy, cols0, cols1, fx,
                          acc, out, write_weights, weights_out)
                    continue
                for i in range(n):
                    raw_n[i] = raw_narrow_maps[i, y, x]
                    raw_w[i] = raw_wide_maps[i, y, x]
            _normalise_pair(y, x, valids, fallbacks, has_fallback, raw_n, raw_w, w_narrow, w_wide)
            _emit(y, x, w_narrow, w_wide, layers, lows, gains, rows0, rows1, fy, cols0, cols1, fx, acc, out,
                  write_weights, weights_out)


# ---------------------------------------------------------------------------------------------
# public API


def _as_tuple(arrays: Sequence[np.ndarray], dtype) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(a, dtype=dtype) for a in arrays)


def _zone_radius(params: FusionParams) -> int:
    """Columns each side of a seam where a feather weight is neither 0 nor 1."""
    return max(1, int(np.ceil(max(params.wide_feather, params.narrow_feather) / 2 - 0.5)))


def _previous_cameras(overlaps: Sequence, n: int) -> np.ndarray:
    prev = np.zeros(n, np.int64)
    for overlap in overlaps:
        prev[overlap.right] = overlap.left
    return prev


def _needed_low_columns(spans, n: int, width: int, scale: int, low_width: int, reach: int,
                        pad: int) -> list[np.ndarray]:
    """Per camera, the padded low-resolution columns whose block averages the fusion reads
    (through the blur and the bilinear upsampling): all of them without seam spans, else those
    near the columns within `reach` of the camera's two seams."""
    padded_source = np.mod(np.arange(low_width + 2 * pad) - pad, low_width)
    if spans is None:
        return [np.ones(low_width + 2 * pad, np.bool_) for _ in range(n)]
    starts, lengths = spans
    half = width // 2
    out = []
    for i in range(n):
        needed = np.zeros(low_width, np.bool_)
        for seam in (starts[i], np.mod(starts[i] + lengths[i], width)):
            offsets = np.mod(seam - seam[0] + half, width) - half
            lo, hi = seam[0] + offsets.min() - reach, seam[0] + offsets.max() + reach
            needed[np.mod(np.arange(lo // scale - 1, hi // scale + 2), low_width)] = True
        grown = np.zeros(low_width, np.bool_)
        cols = np.flatnonzero(needed)
        for d in range(-pad - 1, pad + 2):
            grown[np.mod(cols + d, low_width)] = True
        out.append(grown[padded_source])
    return out


class TwoBandFusion:
    """Per-group two-band fusion of N ERP layers of one grid (buffers kept; one caller at a time)."""

    def __init__(self, grid: ErpGrid, n_cameras: int, params: FusionParams = FusionParams(),
                 channels: int = 3, threads: int = 1) -> None:
        if n_cameras < 1:
            raise ValueError('need at least one camera')
        self.grid, self.n, self.params, self.channels = grid, int(n_cameras), params, int(channels)
        self.threads = int(threads)  # core.render_threads; the result does not depend on it
        self._row_chunks = row_chunks(grid.height, ROW_CHUNKS_PER_THREAD * self.threads)
        height, width = grid.shape
        self._low = [_LowBand(height, width, channels, params) for _ in range(n_cameras)]
        self._out = np.empty((height, width, channels), np.uint8)
        self._radius = _zone_radius(params)
        self.low_band_s = 0.0

    @property
    def read_margin(self) -> int:
        """Columns beyond a seam's extreme positions within which the fusion reads a camera's layer
        (feather zone, then the low band's blocks, blur support and bilinear taps)."""
        low = self._low[0]
        return self._radius + 1 + (low.pad + 4) * low.scale

    def __call__(self, layers: Sequence[np.ndarray], valid_masks: Sequence[np.ndarray], seams=None,
                 overlaps: Sequence | None = None, fallback_weights: Sequence[np.ndarray] | None = None,
                 gains=None, out: np.ndarray | None = None) -> np.ndarray:
        """Fused ERP (H, W, C) uint8.

        layers: N uint8 (H, W, C) warped images; valid_masks: N bool (H, W); seams: dict overlap
        index -> SeamPath (or list by overlap index, None entries allowed) for `overlaps`
        (ProjectionBank.overlaps); fallback_weights: N float32 confidence maps (Layer.weight);
        gains: N scalars or N x C per-channel exposure gains.  The result is a kept buffer
        (overwritten by the next call) unless `out` is given.
        """
        return self._run(layers, valid_masks, seams, overlaps, fallback_weights, gains, out, None)

    def weights(self, valid_masks: Sequence[np.ndarray], seams=None, overlaps: Sequence | None = None,
                fallback_weights: Sequence[np.ndarray] | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The (wide, narrow) weight maps the fusion uses, each N float32 (H, W)."""
        height, width = self.grid.shape
        maps = np.zeros((2, self.n, height, width), np.float32)
        dummy = [np.zeros((height, width, self.channels), np.uint8)] * self.n
        self._run(dummy, valid_masks, seams, overlaps, fallback_weights, None,
                  np.empty((height, width, self.channels), np.uint8), maps)
        return list(maps[0]), list(maps[1])

    def _run(self, layers, valid_masks, seams, overlaps, fallback_weights, gains, out, weights_out):
        height, width = self.grid.shape
        n, params = self.n, self.params
        if len(layers) != n or len(valid_masks) != n:
            raise ValueError(f'expected {n} layers and masks, got {len(layers)} and {len(valid_masks)}')
        layers_t = tuple(np.ascontiguousarray(a) for a in layers)
        for layer in layers_t:
            if layer.shape != (height, width, self.channels) or layer.dtype != np.uint8:
                raise ValueError(f'layers must be uint8 {(height, width, self.channels)}, got '
                                 f'{layer.dtype} {layer.shape}')
        valids = _as_tuple(valid_masks, np.bool_)
        has_fallback = fallback_weights is not None
        fallbacks = _as_tuple(fallback_weights, np.float32) if has_fallback \
            else tuple(np.zeros((1, 1), np.float32) for _ in range(n))
        gain_array = np.ones((n, self.channels), np.float64)
        if gains is not None:
            gain_array[:] = np.asarray(gains, np.float64).reshape(n, -1)
        overlaps = list(overlaps or [])
        spans = ownership_spans(overlaps, seams, n, height, width)
        if spans is not None:
            starts, lengths = spans
            raw_wide = raw_narrow = np.zeros((n, 1, 1), np.float32)
            owner = np.zeros((1, 1), np.int8)
        else:
            starts = lengths = np.zeros((n, 1), np.int32)
            scores = [w if w is not None else None for w in (fallback_weights or [None] * n)]
            owner = _confidence_owner(valids, scores).astype(np.int8)
            raw_wide = np.stack([wrapped_feather(owner == i, params.wide_feather) for i in range(n)])
            raw_narrow = np.stack([wrapped_feather(owner == i, params.narrow_feather) for i in range(n)])
        sampler = self._low[0]
        needed = _needed_low_columns(spans, n, width, sampler.scale, sampler.w, self._radius + 1,
                                     sampler.pad)
        started = time.perf_counter()
        lows = tuple(parallel_map(lambda i: self._low[i].compute(layers_t[i], valids[i], needed[i]),
                                  range(n), self.threads))
        self.low_band_s = time.perf_counter() - started  # the last call's low bands (core.formation.stage_times)
        target = self._out if out is None else out
        write = weights_out is not None
        weights_out = weights_out if write else np.zeros((2, n, 1, 1), np.float32)
        prev_of = _previous_cameras(overlaps, n)
        structured = np.zeros(height, np.bool_)
        if spans is not None:
            _structured_rows(starts, lengths, prev_of, self._radius, width, structured)

        def fuse_rows(rows: tuple[int, int]) -> None:
            if spans is not None:
                _interior_kernel(layers_t, gain_array, starts, lengths, self._radius, structured, *rows, target)
            _fuse_kernel(layers_t, valids, fallbacks, has_fallback, spans is not None, starts, lengths,
                         prev_of, raw_wide, raw_narrow, owner, float(params.wide_feather),
                         float(params.narrow_feather), self._radius, gain_array, lows, *sampler.tables,
                         structured, *rows, target, write, weights_out)

        parallel_map(fuse_rows, self._row_chunks, self.threads)
        return target


def fusion_weights(valid_masks: Sequence[np.ndarray], fallback_weights: Sequence[np.ndarray] | None = None,
                   overlaps: Sequence | None = None, seams=None,
                   params: FusionParams = FusionParams()) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(wide, narrow) normalised blend weights, N float32 (H, W) each, exactly as TwoBandFusion uses
    them: ownership from the seams of `overlaps` (dict overlap index -> SeamPath, or list), else from
    the maximal confidence weight; see the module docstring for the feather and validity rules."""
    height, width = valid_masks[0].shape
    fusion = TwoBandFusion(ErpGrid(width, height), len(valid_masks), params)
    return fusion.weights(valid_masks, seams, overlaps, fallback_weights)
