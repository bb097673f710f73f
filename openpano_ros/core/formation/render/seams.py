"""Seam search in the overlap bands of adjacent cameras (paper Sec. IV-B, eqs. seam-objective and
seam-image-cost).

Overlap p of cameras `left` (smaller longitude) and `right` has its seam at one ERP column s_y per
row inside the band [c_p - B_s, c_p + B_s] (columns wrap).  Pixels left of the seam (smaller
longitude) belong to `left`, the seam column and pixels right of it to `right`.

Image cost on the two exposure-corrected layers cut to the band (all terms dimensionless):

    C = D_c + 0.75 D_s + 0.35 D_f + 0.30 D_g + 0.35 E

* D_c = mean absolute RGB difference / 255;
* D_s = G_4 * D_c, Gaussian sigma 4 px (kernel truncated at 3 sigma, border reflect);
* D_f = max filter of D_c, horizontal/vertical radii 18/6 px (a 37 x 13 rectangular dilation);
* D_g = |g_a - g_b| / (g_a + g_b + GRADIENT_EPS), g = 3x3 Sobel magnitude of the grey image;
  GRADIENT_EPS = 32 (the Sobel response of an 8-grey-level step) keeps sensor noise in flat areas
  from reading as a full gradient mismatch; D_g is in [0, 1);
* E = min(1, max(g_a, g_b) / EDGE_NORM), EDGE_NORM = 4 * 255 = 1020, the 3x3 Sobel magnitude of a
  full-contrast (0 -> 255) step edge.  A fixed normalisation (no per-frame percentile) keeps the
  cost of a static scene constant over time.
* Pixels where not both layers are valid cost INVALID_COST = 8 (more than any valid pixel can cost,
  2.75), so the path stays in the common area whenever one exists.

Dynamic programme (numba kernel, backtracking included) over rows y:

    min sum_y C(y, s_y) + lambda_c d_c^2 + lambda_t d_t^2,
    d_c = delta_W(s_y, c_p) / B_s,   d_t = delta_W(s_y, s_y^{t-1}) / (2 B_s),
    |s_y - s_{y-1}| <= 2,  |s_y - s_y^{t-1}| <= 16 (hard: the states of row y are restricted to
    the previous path +- 16; without a previous path neither term nor constraint applies).

Adaptive search ("ours") solves B_s = 72 and 120 on the same cost image (computed once on the
120 band; the 72 band is its centre crop, so the image cost of a pixel does not depend on B_s) and
keeps the wide path only if its mean robust cost is at least 0.01 lower.  Mean robust cost: the
image cost C along the path, one value per row, winsorized at its 90th percentile (values above
the percentile are replaced by it), then averaged.  A candidate that cannot meet the temporal
constraint (e.g. the previous path lies outside the narrow band) is infeasible and not chosen; if
no candidate is feasible (only after a change of band geometry) the tracker restarts without the
temporal term.

On ERPs at least twice 1280 columns wide the search runs on every k-th row and column
(`SeamTracker` step; methods.seam.seam_search_step), the paths returned at full resolution (at
2560x1280 a render with a search takes 0.6x the time, the paths differ in colour 0-14 % more).

Longer than most modules (~590 lines): the cost terms, the numba DP and the tracker that carries
a path from frame to frame are one algorithm of the paper and are tested as one.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numba import njit

from openpano_ros.core.geometry.erp import rounded_column, scaled_px

EDGE_NORM = 4.0 * 255.0
GRADIENT_EPS = 32.0
INVALID_COST = 8.0
ROBUST_PERCENTILE = 90.0


@dataclass(frozen=True)
class SeamParams:
    """Frozen seam settings of the paper (Sec. IV-B); lengths in pixels of a 1280-wide ERP (see
    `scaled_to`)."""

    half_width: int = 72  # B_s of per-seam search
    adaptive_half_widths: tuple[int, ...] = (72, 120)  # B_s candidates of the adaptive search
    adaptive_min_gain: float = 0.01  # wider path needs this much lower mean robust cost
    lambda_c: float = 0.10
    lambda_t: float = 0.20
    max_row_step: int = 2  # |s_y - s_{y-1}|
    max_frame_step: int = 16  # |s_y - s_y^{t-1}|
    w_smooth: float = 0.75
    w_max: float = 0.35
    w_gradient: float = 0.30
    w_edge: float = 0.35
    smooth_sigma: float = 4.0
    max_radius_x: int = 18
    max_radius_y: int = 6
    invalid_cost: float = INVALID_COST
    robust_percentile: float = ROBUST_PERCENTILE

    def __post_init__(self) -> None:
        if self.half_width < 1 or any(b < 1 for b in self.adaptive_half_widths):
            raise ValueError('seam half-widths must be positive')
        if self.max_row_step < 0 or self.max_frame_step < 0:
            raise ValueError('seam step limits must be non-negative')

    def scaled_to(self, width: int) -> SeamParams:
        """The same angular settings on an ERP `width` columns wide: band half-widths, the
        frame-to-frame step, the smoothing sigma and the max-filter radii scale with the width
        (the row step |s_y - s_{y-1}| is a slope and stays)."""
        def px(value: float, least: int = 1) -> int:
            return max(least, round(scaled_px(value, width)))
        return replace(self, half_width=px(self.half_width),
                       adaptive_half_widths=tuple(px(b) for b in self.adaptive_half_widths),
                       max_frame_step=px(self.max_frame_step, 0), smooth_sigma=scaled_px(self.smooth_sigma, width),
                       max_radius_x=px(self.max_radius_x, 0), max_radius_y=px(self.max_radius_y, 0))


@dataclass(frozen=True)
class SeamPath:
    """One seam: absolute ERP column per row, the half-width B_s it was found with, its mean robust
    image cost, and the total DP objective."""

    columns: np.ndarray  # (H,) int32 in [0, W)
    half_width: int
    cost: float
    objective: float = float('nan')


def straight_seams(overlaps, height: int, width: int) -> dict[int, SeamPath]:
    """Seams at the rounded overlap centres, for methods without seam search."""
    return {o.index: SeamPath(np.full(height, rounded_column(o.centre_column) % width, np.int32), 0, 0.0)
            for o in overlaps}


# ---------------------------------------------------------------------------------------------
# bands


def extract_band(image: np.ndarray, centre_column: float, half_width: int) -> np.ndarray:
    """Columns round(c) - B .. round(c) + B of `image` (..., W[, C]) with wrap, as a contiguous copy."""
    width = image.shape[1]
    if 2 * half_width + 1 > width:
        raise ValueError(f'band of half-width {half_width} does not fit an image {width} wide')
    start = (rounded_column(centre_column) - half_width) % width
    stop = start + 2 * half_width + 1
    if stop <= width:
        return np.ascontiguousarray(image[:, start:stop])
    return np.concatenate((image[:, start:], image[:, :stop - width]), axis=1)


# ---------------------------------------------------------------------------------------------
# image cost


@njit(cache=True, error_model='numpy', nogil=True)
def _band_terms(layer_a, layer_b, valid_a, valid_b, start, step, tables_a, tables_b, levels_a, levels_b, use_levels,
                dc, grey_a, grey_b, both):
    """One pass over the band columns start, start + step, ... (Wb of them, wrapping) of every
    step-th row of two (H, W, 3) uint8 layers, each byte mapped through its gain table (C, 256) (of
    its layer's fall-off level at the pixel with `use_levels`, `levels_*` (H, W) uint8 into
    `tables_*` (L, C, 256); else the first): D_c (channel mean of |a - b| / 255) into dc (H / step,
    Wb) float32, the grey images (cv2's RGB2GRAY: 15-bit weights, rounded) and the validity of both
    layers."""
    height, band = dc.shape
    width = layer_a.shape[1]
    scale = np.float32(1.0 / (255.0 * 3))
    for row in range(height):
        y = row * step
        ra, rb = layer_a[y].ravel(), layer_b[y].ravel()  # views: the layers are C-contiguous
        va, vb = valid_a[y], valid_b[y]
        d, qa, qb, bo = dc[row], grey_a[row], grey_b[row], both[row]
        for k in range(band):
            column = start + k * step
            x = np.uint64(column if column < width else column - width)  # unsigned: no negative-index wrap tests
            ta = tables_a[levels_a[y, x]] if use_levels else tables_a[0]
            tb = tables_b[levels_b[y, x]] if use_levels else tables_b[0]
            i, j, m = np.uint64(3) * x, np.uint64(3) * x + np.uint64(1), np.uint64(3) * x + np.uint64(2)
            a0, a1, a2 = np.int32(ta[0, ra[i]]), np.int32(ta[1, ra[j]]), np.int32(ta[2, ra[m]])
            b0, b1, b2 = np.int32(tb[0, rb[i]]), np.int32(tb[1, rb[j]]), np.int32(tb[2, rb[m]])
            d[k] = np.float32(abs(a0 - b0) + abs(a1 - b1) + abs(a2 - b2)) * scale
            qa[k] = np.uint8((a0 * 9798 + a1 * 19235 + a2 * 3735 + 16384) >> 15)
            qb[k] = np.uint8((b0 * 9798 + b1 * 19235 + b2 * 3735 + 16384) >> 15)
            bo[k] = va[x] & vb[x]


@njit(cache=True, fastmath=True, error_model='numpy', nogil=True)
def _combine_cost(dc, ds, df, gxa, gya, gxb, gyb, valid, w_s, w_f, w_g, w_e, invalid_cost, out):
    height, width = dc.shape
    inv_edge = np.float32(1.0 / EDGE_NORM)
    eps = np.float32(GRADIENT_EPS)
    one = np.float32(1.0)
    for y in range(height):
        for x in range(width):
            ax = np.float32(gxa[y, x])
            ay = np.float32(gya[y, x])
            bx = np.float32(gxb[y, x])
            by = np.float32(gyb[y, x])
            ga = np.sqrt(ax * ax + ay * ay)
            gb = np.sqrt(bx * bx + by * by)
            dg = abs(ga - gb) / (ga + gb + eps)
            edge = min(max(ga, gb) * inv_edge, one)
            value = dc[y, x] + w_s * ds[y, x] + w_f * df[y, x] + w_g * dg + w_e * edge
            out[y, x] = value if valid[y, x] else invalid_cost


@njit(cache=True, error_model='numpy', nogil=True)
def _path_values(layer_a, layer_b, valid_a, valid_b, columns, gains_a, gains_b, levels_a, levels_b, use_levels,
                 invalid_cost, out):
    """Per row y, at column columns[y]: mean over channels of |min(g_a a, 255) - min(g_b b, 255)| / 255
    in float32 (channels summed in order; g the gains (L, C) of the pixel's fall-off level with
    `use_levels`, else the first), invalid_cost where not both layers are valid."""
    channels = layer_a.shape[2]
    top = np.float32(255.0)
    for y in range(columns.shape[0]):
        x = columns[y]
        if not (valid_a[y, x] and valid_b[y, x]):
            out[y] = invalid_cost
            continue
        gain_a = gains_a[levels_a[y, x]] if use_levels else gains_a[0]
        gain_b = gains_b[levels_b[y, x]] if use_levels else gains_b[0]
        total = np.float32(0.0)
        for c in range(channels):
            a = min(np.float32(layer_a[y, x, c]) * gain_a[c], top)
            b = min(np.float32(layer_b[y, x, c]) * gain_b[c], top)
            total += abs(a - b)
        out[y] = total / np.float32(channels) / top


NO_LEVELS = np.zeros((1, 1), np.uint8)  # the level map of a layer without fall-off correction
Falloff = tuple[np.ndarray, np.ndarray]  # a layer's fall-off levels (H, W) uint8 and their factors (L,)


def _leveled_gains(gain, layer: np.ndarray, falloff: Falloff | None) -> np.ndarray:
    """A scalar or per-channel gain (None: 1) as float32 (L, C): one row, or one per fall-off level
    (the gain times the level's factor)."""
    channels = layer.shape[2] if layer.ndim == 3 else 1
    gain = np.broadcast_to(np.asarray(1.0 if gain is None else gain, np.float64).reshape(-1), (channels,))
    factors = np.ones(1) if falloff is None else falloff[1]
    return np.ascontiguousarray((factors[:, None] * gain[None, :]).astype(np.float32))


def _gaussian_ksize(sigma: float) -> int:
    return 2 * int(np.ceil(3.0 * sigma)) + 1


IDENTITY_TABLE = np.repeat(np.arange(256, dtype=np.uint8)[None, :], 3, axis=0)  # (C, 256): no gain


def band_terms(layer_a: np.ndarray, layer_b: np.ndarray, valid_a: np.ndarray, valid_b: np.ndarray, start: int,
               band: int, table_a: np.ndarray = IDENTITY_TABLE, table_b: np.ndarray = IDENTITY_TABLE,
               levels_a: np.ndarray | None = None, levels_b: np.ndarray | None = None,
               step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(D_c, grey a, grey b, valid both), each (H, band), of the columns start .. start + band - 1
    (wrapping) of two uint8 RGB layers (H, W, 3) with gain tables (3, 256) (`channel_tables`):
    the same values as cutting the bands, multiplying them by the gains (cv2.multiply), taking
    their cv2.absdiff channel mean and cv2.cvtColor RGB2GRAY, in one pass without copies. With the
    layers' fall-off level maps `levels_*` (H, W) the tables are (L, 3, 256) (`leveled_tables`), one
    per level: the same values as `gains.apply_gains` with that fall-off, then the cut. With `step`
    k, of every k-th row and of the columns start, start + k, ... (band of them): the same as the
    terms of the layers decimated by k, each (ceil(H / k), band)."""
    if layer_a.ndim != 3 or layer_a.shape[2] != 3 or layer_a.shape != layer_b.shape:
        raise ValueError(f'seam layers must be RGB (H, W, 3) of one shape, got {layer_a.shape}, {layer_b.shape}')
    if band * step > layer_a.shape[1]:
        raise ValueError(f'band of {band} columns every {step} does not fit layers {layer_a.shape[1]} wide')
    height = -(-layer_a.shape[0] // step)
    dc = np.empty((height, band), np.float32)
    grey_a, grey_b = np.empty((height, band), np.uint8), np.empty((height, band), np.uint8)
    both = np.empty((height, band), np.bool_)
    tables_a, tables_b = (np.ascontiguousarray(t.reshape(-1, *t.shape[-2:])) for t in (table_a, table_b))
    if levels_a is None or levels_b is None:
        levels_a = levels_b = None
    _band_terms(np.ascontiguousarray(layer_a), np.ascontiguousarray(layer_b), np.ascontiguousarray(valid_a, np.bool_),
                np.ascontiguousarray(valid_b, np.bool_), int(start) % layer_a.shape[1], int(step), tables_a, tables_b,
                NO_LEVELS if levels_a is None else levels_a, NO_LEVELS if levels_b is None else levels_b,
                levels_a is not None, dc, grey_a, grey_b, both)
    return dc, grey_a, grey_b, both


def seam_cost(band_a: np.ndarray, band_b: np.ndarray, valid_both: np.ndarray,
              params: SeamParams = SeamParams()) -> np.ndarray:
    """Image cost C (H, Wb) float32 of two uint8 RGB bands (H, Wb, 3); `valid_both` (H, Wb) bool."""
    if band_a.shape != band_b.shape or band_a.shape[:2] != valid_both.shape:
        raise ValueError(f'band shapes differ: {band_a.shape}, {band_b.shape}, {valid_both.shape}')
    dc, grey_a, grey_b, _ = band_terms(np.ascontiguousarray(band_a), np.ascontiguousarray(band_b), valid_both,
                                       valid_both, 0, band_a.shape[1])
    return cost_from_terms(dc, grey_a, grey_b, valid_both, params)


def cost_from_terms(dc: np.ndarray, grey_a: np.ndarray, grey_b: np.ndarray, valid_both: np.ndarray,
                    params: SeamParams = SeamParams()) -> np.ndarray:
    """Image cost C (H, Wb) float32 from `band_terms`: the smoothed and max-filtered D_c, the
    gradient terms of the grey images, INVALID_COST where not both are valid."""
    k = _gaussian_ksize(params.smooth_sigma)
    ds = cv2.GaussianBlur(dc, (k, k), params.smooth_sigma, borderType=cv2.BORDER_REFLECT_101)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT,
                                       (2 * params.max_radius_x + 1, 2 * params.max_radius_y + 1))
    df = cv2.dilate(dc, kernel, borderType=cv2.BORDER_REPLICATE)
    gxa = cv2.Sobel(grey_a, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    gya = cv2.Sobel(grey_a, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    gxb = cv2.Sobel(grey_b, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    gyb = cv2.Sobel(grey_b, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    out = np.empty(dc.shape, np.float32)
    _combine_cost(dc, ds, df, gxa, gya, gxb, gyb, np.ascontiguousarray(valid_both, dtype=np.bool_),
                  np.float32(params.w_smooth), np.float32(params.w_max), np.float32(params.w_gradient),
                  np.float32(params.w_edge), np.float32(params.invalid_cost), out)
    return out


# ---------------------------------------------------------------------------------------------
# dynamic programme


@njit(cache=True, error_model='numpy', nogil=True)
def _seam_dp(cost, centre, half_width, lambda_c, lambda_t, max_step, prev, has_prev,
             max_frame_step, path):
    """Minimise the seam objective over band offsets 0..Wb-1; returns (feasible, objective).

    `centre`: c_p as a (fractional) band offset; `prev`: previous path as band offsets (may lie
    outside the band); `path` (H,) int32 receives the optimal offsets.  Accumulators are padded
    by `max_step` infinite states on both sides, and states outside the row's temporal window
    stay infinite, so the transition minimum needs no bounds tests.
    """
    height, width = cost.shape
    inf = np.inf
    pad = max_step
    acc_prev = np.full(width + 2 * pad, inf)
    acc_cur = np.full(width + 2 * pad, inf)
    back = np.empty((height, width), np.int8)
    inv_c = 1.0 / half_width
    inv_t = 1.0 / (2.0 * half_width)
    prev_lo, prev_hi = 0, -1
    for y in range(height):
        lo, hi = 0, width - 1
        if has_prev:
            lo = max(lo, prev[y] - max_frame_step)
            hi = min(hi, prev[y] + max_frame_step)
            if lo > hi:
                return False, inf
        feasible = False
        for k in range(lo, hi + 1):
            dcn = (k - centre) * inv_c
            unary = cost[y, k] + lambda_c * dcn * dcn
            if has_prev:
                dtn = (k - prev[y]) * inv_t
                unary += lambda_t * dtn * dtn
            if y == 0:
                acc_cur[k + pad] = unary
                feasible = True
                continue
            # order 0, -1, +1, -2, +2, ...: ties keep the path straight
            best = acc_prev[k + pad]
            arg = 0
            for d in range(1, max_step + 1):
                v = acc_prev[k + pad - d]
                if v < best:
                    best = v
                    arg = -d
                v = acc_prev[k + pad + d]
                if v < best:
                    best = v
                    arg = d
            acc_cur[k + pad] = unary + best
            back[y, k] = arg
            if best < inf:
                feasible = True
        if not feasible:
            return False, inf
        for k in range(prev_lo, prev_hi + 1):  # clear the old row where it was written
            acc_prev[k + pad] = inf
        acc_prev, acc_cur = acc_cur, acc_prev
        prev_lo, prev_hi = lo, hi
    best = inf
    arg = prev_lo
    for k in range(prev_lo, prev_hi + 1):
        if acc_prev[k + pad] < best:
            best = acc_prev[k + pad]
            arg = k
    path[height - 1] = arg
    for y in range(height - 1, 0, -1):
        arg = arg + back[y, arg]
        path[y - 1] = arg
    return True, best


def solve_seam(cost: np.ndarray, centre_offset: float, half_width: int, params: SeamParams = SeamParams(),
               prev_offsets: np.ndarray | None = None) -> tuple[np.ndarray | None, float]:
    """DP on a band cost (H, Wb): optimal path as band offsets (H,) int32 and its objective.

    `centre_offset` is c_p in band coordinates, `prev_offsets` the previous path in band coordinates
    (any integers, also outside the band).  Returns (None, inf) when the temporal constraint
    cannot be met.
    """
    cost = np.asarray(cost, dtype=np.float32)
    height = cost.shape[0]
    path = np.empty(height, np.int32)
    has_prev = prev_offsets is not None
    prev = (np.ascontiguousarray(prev_offsets, dtype=np.int32) if has_prev else np.zeros(height, np.int32))
    if prev.shape != (height,):
        raise ValueError(f'previous path must have {height} rows, got {prev.shape}')
    feasible, objective = _seam_dp(cost, float(centre_offset), float(half_width), float(params.lambda_c),
                                   float(params.lambda_t), int(params.max_row_step), prev, has_prev,
                                   int(params.max_frame_step), path)
    return (path, float(objective)) if feasible else (None, float('inf'))


def robust_path_cost(cost: np.ndarray, offsets: np.ndarray, percentile: float = ROBUST_PERCENTILE) -> float:
    """Mean image cost along a path after winsorizing the per-row values at `percentile`."""
    values = cost[np.arange(cost.shape[0]), offsets]
    position = percentile / 100.0 * (values.size - 1)  # numpy's default (linear) percentile
    low = int(np.floor(position))
    high = min(low + 1, values.size - 1)
    ordered = np.partition(values, (low, high))
    cap = ordered[low] + (ordered[high] - ordered[low]) * (position - low)
    return float(np.minimum(values, cap).mean())


# ---------------------------------------------------------------------------------------------
# tracker


class SeamTracker:
    """Temporal seam of one overlap (cameras `left`, `right`, bisector column `centre_column`).

    Holds the previous path; `update` finds the next one under the frame-to-frame constraint.
    Band half-widths larger than (W - 1) / 2 are clipped to fit the ERP. With `step` k the search
    runs on every k-th row and column of layers k times the size of its grid (`width` columns,
    `centre_column` on it), and `update` and `reuse` take and return the layers' full resolution
    (each path column times k, each row k times).
    """

    def __init__(self, centre_column: float, width: int, params: SeamParams = SeamParams(), step: int = 1) -> None:
        self.centre_column = float(np.mod(centre_column, width))
        self.width = int(width)
        self.step = int(step)
        self.params = params
        limit = (self.width - 1) // 2
        self._narrow = min(params.half_width, limit)
        self._candidates = tuple(sorted({min(b, limit) for b in params.adaptive_half_widths}))
        self._previous: np.ndarray | None = None  # absolute columns (H,)
        self._found: SeamPath | None = None  # the last path a search found from layers (update)
        self._found_difference = float('inf')  # its path_difference then (reuse compares with it)
        # seconds by piece (terms, cost, narrow/wide_try, reuse_check), summed until the caller clears it
        self.timings: dict[str, float] = {}

    @classmethod
    def for_overlap(cls, overlap, width: int, params: SeamParams = SeamParams(), step: int = 1) -> SeamTracker:
        """The tracker of an overlap of an ERP `width` columns wide, searched on every `step`-th pixel
        (`params` at the search grid's width)."""
        return cls(overlap.centre_column / step, width // step, params, step)

    def _full(self, path: SeamPath, height: int) -> SeamPath:
        """A path of the search grid on the layers' `height` rows (the same path at step 1)."""
        if self.step == 1:
            return path
        columns = np.repeat(path.columns * self.step, self.step)[:height].astype(np.int32)
        return replace(path, columns=columns, half_width=path.half_width * self.step)

    @property
    def previous(self) -> np.ndarray | None:
        return self._previous

    def reset(self) -> None:
        self._previous = None

    def _half_widths(self, adaptive: bool) -> tuple[int, ...]:
        return self._candidates if adaptive else (self._narrow,)

    def band_half_width(self, adaptive: bool) -> int:
        """Half-width of the band `update_from_cost` expects."""
        return max(self._half_widths(adaptive))

    def update(self, layer_left: np.ndarray, layer_right: np.ndarray, valid_left: np.ndarray,
               valid_right: np.ndarray, adaptive: bool = True, gain_left=None, gain_right=None,
               falloff_left: Falloff | None = None, falloff_right: Falloff | None = None) -> SeamPath:
        """Next seam from full ERP layers (H, W, 3) uint8 and validity masks (H, W) bool.

        Optional exposure gains (scalar or RGB) multiply the band pixels (saturated) before the cost,
        with both layers' fall-off (`Falloff`) times the factor of each pixel's level.
        """
        half, step = self.band_half_width(adaptive), self.step
        start = time.perf_counter()
        if falloff_left is not None and falloff_right is not None:
            tables = (leveled_tables(gain_left, falloff_left[1]), leveled_tables(gain_right, falloff_right[1]),
                      falloff_left[0], falloff_right[0])
        else:
            tables = (channel_tables(gain_left), channel_tables(gain_right))
        terms = band_terms(layer_left, layer_right, valid_left, valid_right,
                           step * (rounded_column(self.centre_column) - half), 2 * half + 1, *tables, step=step)
        self.timings['terms'] = (termed := time.perf_counter()) - start
        cost = cost_from_terms(*terms, self.params)
        self.timings['cost'] = time.perf_counter() - termed
        path = self._full(self.update_from_cost(cost, adaptive), layer_left.shape[0])
        self._found_difference = self.path_difference(layer_left, layer_right, valid_left, valid_right, path.columns,
                                                      gain_left, gain_right, falloff_left, falloff_right)
        return path

    def path_difference(self, layer_left: np.ndarray, layer_right: np.ndarray, valid_left: np.ndarray,
                        valid_right: np.ndarray, columns: np.ndarray, gain_left=None, gain_right=None,
                        falloff_left: Falloff | None = None, falloff_right: Falloff | None = None) -> float:
        """Mean colour difference D_c of the two layers at a path's pixels (one per row, gains and
        fall-off applied, rows not valid in both at INVALID_COST), winsorized like the path cost: what
        `reuse` compares."""
        values = np.empty(columns.shape[0], np.float32)
        left_3d, right_3d = (layer.reshape(layer.shape[:2] + (-1,)) for layer in (layer_left, layer_right))
        if falloff_left is None or falloff_right is None:
            falloff_left = falloff_right = None
        _path_values(left_3d, right_3d, valid_left, valid_right, np.asarray(columns, np.int64),
                     _leveled_gains(gain_left, layer_left, falloff_left),
                     _leveled_gains(gain_right, layer_right, falloff_right),
                     NO_LEVELS if falloff_left is None else falloff_left[0],
                     NO_LEVELS if falloff_right is None else falloff_right[0], falloff_left is not None,
                     np.float32(self.params.invalid_cost), values)
        return robust_path_cost(values[:, None], np.zeros(values.size, np.int64), self.params.robust_percentile)

    def reuse(self, layer_left: np.ndarray, layer_right: np.ndarray, valid_left: np.ndarray,
              valid_right: np.ndarray, bound: float, gain_left=None, gain_right=None,
              falloff_left: Falloff | None = None, falloff_right: Falloff | None = None) -> SeamPath | None:
        """The previous path again, without a search, if the colour difference along it on these
        layers (`path_difference`) is at most `bound` above its value when the path was found; else
        None. The check reads one pixel per row of each layer."""
        found, previous = self._found, self._previous
        height = layer_left.shape[0]
        if found is None or previous is None or previous.shape[0] != -(-height // self.step):
            return None
        start = time.perf_counter()
        path = self._full(SeamPath(previous, found.half_width, found.cost), height)
        value = self.path_difference(layer_left, layer_right, valid_left, valid_right, path.columns, gain_left,
                                     gain_right, falloff_left, falloff_right)
        self.timings['reuse_check'] = time.perf_counter() - start
        if value > self._found_difference + bound:
            return None
        return path

    def update_from_cost(self, cost: np.ndarray, adaptive: bool = True) -> SeamPath:
        """Next seam from the image cost of the band of half-width `band_half_width(adaptive)`."""
        half = self.band_half_width(adaptive)
        if cost.shape[1] != 2 * half + 1:
            raise ValueError(f'cost band must be {2 * half + 1} columns wide, got {cost.shape[1]}')
        if self._previous is not None and self._previous.shape[0] != cost.shape[0]:
            self._previous = None
        best = self._solve(cost, half, adaptive)
        if best is None:  # previous path unreachable: restart without the temporal term
            self._previous = None
            best = self._solve(cost, half, adaptive)
        if best is None:  # solve_seam fails only on the temporal constraint, dropped above
            raise RuntimeError('no seam path without a previous path')
        self._previous = best.columns
        self._found = best
        self._found_difference = float('inf')  # set by update, which has the layers
        return best

    def _solve(self, cost: np.ndarray, half: int, adaptive: bool) -> SeamPath | None:
        rounded = rounded_column(self.centre_column)
        fraction = self.centre_column - rounded
        chosen: SeamPath | None = None
        widths = self._half_widths(adaptive)
        for b in widths:  # increasing half-width
            start_try = time.perf_counter()
            sub = cost[:, half - b:half + b + 1]
            start = rounded - b
            prev = None
            if self._previous is not None:
                prev = np.mod(self._previous - start + self.width // 2, self.width) - self.width // 2
            offsets, objective = solve_seam(sub, b + fraction, b, self.params, prev)
            path = None if offsets is None else SeamPath(
                np.mod(offsets + start, self.width).astype(np.int32), b,
                robust_path_cost(sub, offsets, self.params.robust_percentile), objective)
            name = 'wide_try' if len(widths) > 1 and b == widths[-1] else 'narrow_try'
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - start_try
            if path is not None and (chosen is None or path.cost <= chosen.cost - self.params.adaptive_min_gain):
                chosen = path
        return chosen


def gain_table(gain, channels: int) -> np.ndarray:
    """cv2.LUT table (1, 256, C) uint8 of a scalar or per-channel gain: each entry is cv2.multiply's
    saturated, rounded product, so a LUT pass equals the multiply bit for bit (in half its time)."""
    gain = np.broadcast_to(np.asarray(gain, dtype=np.float64).reshape(-1), (channels,))
    ramp = np.repeat(np.arange(256, dtype=np.uint8).reshape(1, 256, 1), channels, axis=2)
    scalar = tuple(float(g) for g in gain) + (0.0,) * (4 - channels)
    # cv2's stubs type src2 as a Mat only; a Scalar (4 floats) is what OpenCV takes here
    return cv2.multiply(ramp, scalar).reshape(1, 256, channels)  # pyright: ignore[reportCallIssue, reportArgumentType]


def channel_tables(gain, channels: int = 3) -> np.ndarray:
    """`gain_table` as (C, 256) rows, one per channel (the identity for None)."""
    if gain is None:
        return IDENTITY_TABLE if channels == 3 else np.repeat(IDENTITY_TABLE[:1], channels, axis=0)
    return np.ascontiguousarray(gain_table(gain, channels)[0].T)


def leveled_tables(gain, factors: np.ndarray, channels: int = 3) -> np.ndarray:
    """(L, C, 256) uint8: per fall-off level l and channel c, each byte v times gain[c] * factors[l]
    in float32, rounded half up and saturated (the fall-off correction's pixel rule)."""
    gain = np.broadcast_to(np.asarray(1.0 if gain is None else gain, np.float64).reshape(-1), (channels,))
    per_level = (np.asarray(factors, np.float64)[:, None] * gain[None, :]).astype(np.float32)  # (L, C)
    values = np.arange(256, dtype=np.float32)
    return np.minimum(values[None, None, :] * per_level[..., None] + np.float32(0.5), 255).astype(np.uint8)


def apply_gain(image: np.ndarray, gain, dst: np.ndarray | None = None) -> np.ndarray:
    """uint8 (H, W, C) image times a scalar or per-channel gain, saturated (into `dst`, may be `image`)."""
    channels = image.shape[2] if image.ndim == 3 else 1
    return cv2.LUT(image, gain_table(gain, channels), dst=dst)
