"""Two-band seam fusion of ERP layers (paper Sec. IV-B, eq. two-band-blend).

    P = sum_i w_i^wide L_i + sum_i w_i^narrow H_i,
    L_i = G_sigma * (M_i I_i) / (G_sigma * M_i),  H_i = I_i - L_i,  sigma = 8 px, horizontal wrap.

Ownership and feathers: core.formation.render.ownership (camera i owns, per row, the columns between
its two seams; feathers are ramps of width F centred in front of the seam column).

Validity.  Raw weights are multiplied by the validity masks and renormalised per pixel.  Where no
camera with a positive raw weight is valid, the confidence weights (`Layer.weight`) times validity
take over, and where those are all zero, equal weights for the valid cameras.  So weights are zero
outside each camera's valid mask and sum to 1 wherever any camera is valid (0 where none is).

Low band: core.formation.render.low_band (computed at 1/s resolution and sampled bilinearly).

Exposure gains g_i (scalar or RGB) multiply each layer before fusion: P(g I) = sum w^n g I +
sum (w^w - w^n) g L by linearity of L, applied per pixel inside the kernel (no extra pass). With the
lenses' fall-off corrected (render.gains.FalloffLevels) the gain of camera i at a pixel is g_i / V_i
at its quantised fall-off level there: tables per level, the same lookup; the low band is that of the
uncorrected layer times the pixel's gain (V varies over hundreds of pixels, sigma is 8).

The per-group path is one numba kernel over the ERP plus small per-camera low-band images; with
`threads` > 1 the low bands and row chunks of the kernel run in parallel (core.formation.runtime.render_threads,
same result). One instance keeps its buffers, so it serves one caller at a time. Inside the
per-pixel loops the gains and tables are indexed, never sliced: numba counts references to a slice,
and a gain slice per feather-zone pixel made the fusion kernel 2.2x slower (docs/benchmarks.md).

Longer than most modules (~580 lines) because the fused numba kernels and the small inlined
helpers they share (`_pair_pixel`, `_emit`, `_normalise_pair`) must be read together.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from openpano_ros.core.formation.render.gains import FalloffLevels
from openpano_ros.core.formation.render.low_band import LowBand, sample_low
from openpano_ros.core.formation.render.ownership import confidence_owner, ownership_spans, wrapped_feather
from openpano_ros.core.formation.runtime.render_threads import parallel_map, row_chunks
from openpano_ros.core.geometry.erp import ErpGrid, scaled_px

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

    def scaled_to(self, width: int) -> FusionParams:
        """The same angular settings on an ERP `width` columns wide: sigma, both feathers and the
        low-band reduction scale with the width."""
        return replace(self, sigma=scaled_px(self.sigma, width), wide_feather=scaled_px(self.wide_feather, width),
                       narrow_feather=scaled_px(self.narrow_feather, width),
                       low_band_scale=max(1, round(scaled_px(self.low_band_scale, width))))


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


@njit(cache=True, fastmath=True, nogil=True)
def _gain_tables(gains, out):
    """out[i, l, c, v] = clip(round(gains[i, l, c] * v)) for every byte v (float32, as the pixel rule)."""
    top = np.float32(255.0)
    half = np.float32(0.5)
    for i in range(gains.shape[0]):
        for level in range(gains.shape[1]):
            for c in range(gains.shape[2]):
                gain = np.float32(gains[i, level, c])
                for v in range(256):
                    out[i, level, c, v] = np.uint8(min(np.float32(np.uint8(v)) * gain + half, top))


@njit(cache=True, inline='always', nogil=True)
def _level(levels, use_levels, i, y, x):
    """Camera i's fall-off level at (y, x) (0 without fall-off correction)."""
    if use_levels:
        return levels[i][y, x]
    return 0


@njit(cache=True, inline='always', nogil=True)
def _low_value(low, r0, r1, wy, c0, c1, wx, c, den, fallback):
    if den > 1e-9:
        return sample_low(low, r0, r1, wy, c0, c1, wx, c) / den
    return fallback


@njit(cache=True, inline='always', nogil=True)
def _pair_pixel(y, x, layer_a, layer_b, low_a, low_b, gains, a, level_a, b, level_b, wn_a, wn_b, dw_a, dw_b, r0, r1,
                wy, c0, c1, wx, out):
    """Two-camera seam pixel: sum over a, b of g (wn I + dw L), g = gains[camera, level]."""
    channels = out.shape[2]
    den_a = sample_low(low_a, r0, r1, wy, c0, c1, wx, channels)
    den_b = sample_low(low_b, r0, r1, wy, c0, c1, wx, channels)
    for c in range(channels):
        ia = np.float64(layer_a[y, x, c])
        ib = np.float64(layer_b[y, x, c])
        value = gains[a, level_a, c] * (wn_a * ia + dw_a * _low_value(low_a, r0, r1, wy, c0, c1, wx, c, den_a, ia)) \
            + gains[b, level_b, c] * (wn_b * ib + dw_b * _low_value(low_b, r0, r1, wy, c0, c1, wx, c, den_b, ib))
        out[y, x, c] = _store(value)


@njit(cache=True, inline='always', nogil=True)
def _add_camera(y, x, i, wn, dw, layers, lows, gains, levels, use_levels, r0, r1, wy, c0, c1, wx, acc):
    """acc += g_i (wn I_i + dw L_i) at (y, x), g_i at camera i's fall-off level there."""
    channels = acc.shape[0]
    level = _level(levels, use_levels, i, y, x)
    if dw != 0.0:
        layer = layers[i]
        low = lows[i]
        den = sample_low(low, r0, r1, wy, c0, c1, wx, channels)
        for c in range(channels):
            value = np.float64(layer[y, x, c])
            band = value
            if den > 1e-9:
                band = sample_low(low, r0, r1, wy, c0, c1, wx, c) / den
            acc[c] += gains[i, level, c] * (wn * value + dw * band)
    elif wn != 0.0:
        layer = layers[i]
        for c in range(channels):
            acc[c] += gains[i, level, c] * wn * layer[y, x, c]


@njit(cache=True, inline='always', nogil=True)
def _emit(y, x, w_narrow, w_wide, layers, lows, gains, levels, use_levels, rows0, rows1, fy, cols0, cols1, fx,
          acc, out, write_weights, weights_out):
    n = w_narrow.shape[0]
    for c in range(acc.shape[0]):
        acc[c] = 0.0
    for i in range(n):
        if w_narrow[i] != 0.0 or w_wide[i] != 0.0:
            _add_camera(y, x, i, w_narrow[i], w_wide[i] - w_narrow[i], layers, lows, gains, levels, use_levels,
                        rows0[y], rows1[y],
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


@njit(cache=True, nogil=True)
def _interior_kernel(layers, tables, levels, use_levels, starts, lengths, radius, structured_rows, y0, y1, out):
    """Span interiors of structured rows y0 .. y1 - 1: out = g_b I_b through camera b's gain tables
    (N, L, C, 256) (`_gain_tables`), at its fall-off level per pixel with `use_levels`; validity is fixed
    up by _fuse_kernel."""
    n = starts.shape[0]
    width, channels = out.shape[1], out.shape[2]
    for y in range(y0, y1):
        if not structured_rows[y]:
            continue
        dst = out[y].ravel()
        for b in range(n):
            src = layers[b][y].ravel()
            table = tables[b, 0]
            level = levels[b][y] if use_levels else levels[b][0]
            first = starts[b, y] + radius
            if first >= width:
                first -= width
            stop = first + lengths[b, y] - 2 * radius
            for lo, hi in ((first, min(stop, width)), (0, max(stop - width, 0))):
                # unsigned byte indices: no negative-index tests
                if use_levels:
                    for x in range(np.uint64(lo), np.uint64(hi)):
                        for c in range(np.uint64(channels)):
                            dst[x * np.uint64(channels) + c] = tables[b, level[x], c, src[x * np.uint64(channels) + c]]
                    continue
                if channels == 3:
                    t0, t1, t2 = table[0], table[1], table[2]
                    for i in range(np.uint64(3 * lo), np.uint64(3 * hi), np.uint64(3)):
                        dst[i] = t0[src[i]]
                        dst[i + np.uint64(1)] = t1[src[i + np.uint64(1)]]
                        dst[i + np.uint64(2)] = t2[src[i + np.uint64(2)]]
                    continue
                for x in range(np.uint64(lo), np.uint64(hi)):
                    for c in range(np.uint64(channels)):
                        dst[x * np.uint64(channels) + c] = table[c, src[x * np.uint64(channels) + c]]


@njit(cache=True, error_model='numpy', nogil=True)
def _fuse_kernel(layers, valids, seen, fallbacks, has_fallback, use_spans, starts, lengths, prev_of,
                 raw_wide_maps, raw_narrow_maps, owner, wide_feather, narrow_feather, radius, gains, levels,
                 use_levels, lows,
                 rows0, rows1, fy, cols0, cols1, fx, structured_rows, y0, y1, out, write_weights, weights_out,
                 gap_rows, gap_starts, gap_stops):
    """Every pixel of rows y0 .. y1 - 1 outside the span interiors _interior_kernel wrote; a pixel no
    camera sees (`seen` False) is black at once (the fallback over all cameras would find no one).
    In a span interior only the runs where its camera is invalid (`FusionMasks` gaps) are visited,
    every pixel when weights are written."""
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
                levels_a = levels[a]
                levels_b = levels[b]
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
                        _pair_pixel(y, x, layer_a, layer_b, low_a, low_b, gains,
                                    a, levels_a[y, x] if use_levels else 0,
                                    b, levels_b[y, x] if use_levels else 0, 1.0 - nb, nb,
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
                    elif seen[y, x]:
                        _fallback(y, x, valids, fallbacks, has_fallback, w_wide)
                    _emit(y, x, w_wide, w_wide, layers, lows, gains, levels, use_levels, rows0, rows1, fy, cols0,
                          cols1, fx,
                          acc, out, write_weights, weights_out)
                # interior of b's span: b alone where valid (branch-free run, then the gaps)
                first = s + radius
                if first >= width:
                    first -= width
                count = lengths[b, y] - 2 * radius
                runs = ((first, min(first + count, width)), (0, max(first + count - width, 0)))
                for run in runs:  # the valid pixels were written by _interior_kernel
                    gaps = (0, 1) if write_weights else (gap_rows[b][y], gap_rows[b][y + 1])
                    for k in range(gaps[0], gaps[1]):
                        lo, hi = run
                        if not write_weights:
                            lo, hi = max(lo, gap_starts[b][k]), min(hi, gap_stops[b][k])
                        for x in range(lo, hi):
                            if not seen[y, x]:
                                for c in range(channels):
                                    out[y, x, c] = 0
                                if write_weights:
                                    for i in range(n):
                                        weights_out[0, i, y, x] = 0.0
                                        weights_out[1, i, y, x] = 0.0
                            elif not valid_b[y, x]:
                                _fallback(y, x, valids, fallbacks, has_fallback, w_wide)
                                _emit(y, x, w_wide, w_wide, layers, lows, gains, levels, use_levels, rows0, rows1,
                                      fy, cols0, cols1,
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
                    _emit(y, x, w_narrow, w_narrow, layers, lows, gains, levels, use_levels, rows0, rows1, fy,
                          cols0, cols1, fx,
                          acc, out, write_weights, weights_out)
                    continue
                for i in range(n):
                    raw_n[i] = raw_narrow_maps[i, y, x]
                    raw_w[i] = raw_wide_maps[i, y, x]
            _normalise_pair(y, x, valids, fallbacks, has_fallback, raw_n, raw_w, w_narrow, w_wide)
            _emit(y, x, w_narrow, w_wide, layers, lows, gains, levels, use_levels, rows0, rows1, fy, cols0, cols1, fx,
                  acc, out,
                  write_weights, weights_out)


# ---------------------------------------------------------------------------------------------
# public API


def _as_tuple(arrays: Sequence[np.ndarray], dtype) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(a, dtype=dtype) for a in arrays)


@dataclass(frozen=True, eq=False)
class FusionMasks:
    """What the fusion derives from one set of validity masks (`fusion_masks`): the masks, where any
    camera sees, and per camera the runs of invalid pixels of each row (row r's runs are
    gap_starts[i][k], gap_stops[i][k] for k in gap_rows[i][r] .. gap_rows[i][r + 1] - 1)."""

    valids: tuple[np.ndarray, ...]
    seen: np.ndarray
    gap_rows: tuple[np.ndarray, ...]
    gap_starts: tuple[np.ndarray, ...]
    gap_stops: tuple[np.ndarray, ...]


@njit(cache=True, nogil=True)
def _gap_runs(valid, rows, starts, stops):
    """Runs [start, stop) of False in each row of `valid` (H, W): row y's are entries rows[y] ..
    rows[y + 1] - 1 of starts/stops (sized for the worst case); returns the number of runs."""
    height, width = valid.shape
    count = 0
    for y in range(height):
        rows[y] = count
        x = 0
        while x < width:
            if valid[y, x]:
                x += 1
                continue
            starts[count] = x
            while x < width and not valid[y, x]:
                x += 1
            stops[count] = x
            count += 1
    rows[height] = count
    return count


def fusion_masks(valid_masks: Sequence[np.ndarray]) -> FusionMasks:
    """The mask data of `valid_masks` (N bool (H, W)); computed once per layer set, it may be
    passed to TwoBandFusion in place of the masks."""
    valids = _as_tuple(valid_masks, np.bool_)
    rows, starts, stops = [], [], []
    for valid in valids:
        height, width = valid.shape
        row, start, stop = np.empty(height + 1, np.int32), *(np.empty(height * (width // 2 + 1), np.int32)
                                                               for _ in range(2))
        count = _gap_runs(valid, row, start, stop)
        rows.append(row)
        starts.append(start[:count].copy())
        stops.append(stop[:count].copy())
    return FusionMasks(valids, np.logical_or.reduce(valids), tuple(rows), tuple(starts), tuple(stops))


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
        self.threads = int(threads)  # core.formation.runtime.render_threads; the result does not depend on it
        self._row_chunks = row_chunks(grid.height, ROW_CHUNKS_PER_THREAD * self.threads)
        height, width = grid.shape
        self._low = [LowBand(height, width, channels, params) for _ in range(n_cameras)]
        self._out = np.empty((height, width, channels), np.uint8)
        self._radius = _zone_radius(params)
        self.low_band_s = 0.0

    @property
    def read_margin(self) -> int:
        """Columns beyond a seam's extreme positions within which the fusion reads a camera's layer
        (feather zone, then the low band's blocks, blur support and bilinear taps)."""
        low = self._low[0]
        return self._radius + 1 + (low.pad + 4) * low.scale

    def __call__(self, layers: Sequence[np.ndarray], valid_masks: Sequence[np.ndarray] | FusionMasks, seams=None,
                 overlaps: Sequence | None = None, fallback_weights: Sequence[np.ndarray] | None = None,
                 gains=None, out: np.ndarray | None = None, falloff: FalloffLevels | None = None) -> np.ndarray:
        """Fused ERP (H, W, C) uint8.

        layers: N uint8 (H, W, C) warped images; valid_masks: N bool (H, W) (or their
        `fusion_masks`, kept with a layer set); seams: dict overlap
        index -> SeamPath (or list by overlap index, None entries allowed) for `overlaps`
        (ProjectionBank.overlaps); fallback_weights: N float32 confidence maps (Layer.weight);
        gains: N scalars or N x C per-channel exposure gains; falloff: the lenses' fall-off correction
        (render.gains.FalloffLevels), folded into the gains per pixel.  The result is a kept buffer
        (overwritten by the next call) unless `out` is given.
        """
        return self._run(layers, valid_masks, seams, overlaps, fallback_weights, gains, out, None, falloff)

    def weights(self, valid_masks: Sequence[np.ndarray], seams=None, overlaps: Sequence | None = None,
                fallback_weights: Sequence[np.ndarray] | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The (wide, narrow) weight maps the fusion uses, each N float32 (H, W)."""
        height, width = self.grid.shape
        maps = np.zeros((2, self.n, height, width), np.float32)
        dummy = [np.zeros((height, width, self.channels), np.uint8)] * self.n
        self._run(dummy, valid_masks, seams, overlaps, fallback_weights, None,
                  np.empty((height, width, self.channels), np.uint8), maps)
        return list(maps[0]), list(maps[1])

    def _run(self, layers, valid_masks, seams, overlaps, fallback_weights, gains, out, weights_out, falloff=None):
        height, width = self.grid.shape
        n, params = self.n, self.params
        count = len(valid_masks.valids if isinstance(valid_masks, FusionMasks) else valid_masks)
        if len(layers) != n or count != n:
            raise ValueError(f'expected {n} layers and masks, got {len(layers)} and {count}')
        layers_t = tuple(np.ascontiguousarray(a) for a in layers)
        for layer in layers_t:
            if layer.shape != (height, width, self.channels) or layer.dtype != np.uint8:
                raise ValueError(f'layers must be uint8 {(height, width, self.channels)}, got '
                                 f'{layer.dtype} {layer.shape}')
        masks = valid_masks if isinstance(valid_masks, FusionMasks) else fusion_masks(valid_masks)
        valids, seen = masks.valids, masks.seen  # the kernel skips the pixels no camera sees
        has_fallback = fallback_weights is not None
        fallbacks = _as_tuple(fallback_weights, np.float32) if has_fallback \
            else tuple(np.zeros((1, 1), np.float32) for _ in range(n))
        gain_array = np.ones((n, self.channels), np.float64)
        if gains is not None:
            gain_array[:] = np.asarray(gains, np.float64).reshape(n, -1)
        use_levels = falloff is not None
        gain_levels = np.ascontiguousarray(gain_array[:, None, :] * falloff.factors[None, :, None] if use_levels
                                           else gain_array[:, None, :])  # (N, levels, C)
        levels = falloff.levels if use_levels else tuple(np.zeros((1, 1), np.uint8) for _ in range(n))
        overlaps = list(overlaps or [])
        spans = ownership_spans(overlaps, seams, n, height, width)
        if spans is not None:
            starts, lengths = spans
            raw_wide = raw_narrow = np.zeros((n, 1, 1), np.float32)
            owner = np.zeros((1, 1), np.int8)
        else:
            starts = lengths = np.zeros((n, 1), np.int32)
            scores = [w if w is not None else None for w in (fallback_weights or [None] * n)]
            owner = confidence_owner(valids, scores).astype(np.int8)
            raw_wide = np.stack([wrapped_feather(owner == i, params.wide_feather) for i in range(n)])
            raw_narrow = np.stack([wrapped_feather(owner == i, params.narrow_feather) for i in range(n)])
        sampler = self._low[0]
        needed = _needed_low_columns(spans, n, width, sampler.scale, sampler.w, self._radius + 1,
                                     sampler.pad)
        started = time.perf_counter()
        lows = tuple(parallel_map(lambda i: self._low[i].compute(layers_t[i], valids[i], needed[i]),
                                  range(n), self.threads))
        self.low_band_s = time.perf_counter() - started  # the last call's low bands (runtime.stage_times)
        target = self._out if out is None else out
        write = weights_out is not None
        weights_out = weights_out if write else np.zeros((2, n, 1, 1), np.float32)
        prev_of = _previous_cameras(overlaps, n)
        structured = np.zeros(height, np.bool_)
        if spans is not None:
            _structured_rows(starts, lengths, prev_of, self._radius, width, structured)

        tables = np.empty((*gain_levels.shape, 256), np.uint8)
        _gain_tables(gain_levels, tables)

        def fuse_rows(rows: tuple[int, int]) -> None:
            if spans is not None:
                _interior_kernel(layers_t, tables, levels, use_levels, starts, lengths, self._radius, structured,
                                 *rows, target)
            _fuse_kernel(layers_t, valids, seen, fallbacks, has_fallback, spans is not None, starts, lengths,
                         prev_of, raw_wide, raw_narrow, owner, float(params.wide_feather),
                         float(params.narrow_feather), self._radius, gain_levels, levels, use_levels, lows,
                         *sampler.tables,
                         structured, *rows, target, write, weights_out, masks.gap_rows, masks.gap_starts,
                         masks.gap_stops)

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
