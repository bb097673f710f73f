"""Numerics of the depth-aligned bands (core.formation.estimate.depth): settings, epipolar texture
and photometric confidence, edge-aware filtering, occlusion-aware scanline fill, row profiles,
and the combination of the two cameras' estimates of one band."""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import cv2
import numpy as np

from openpano_ros.core.formation.tear_rule import TEAR_EDGE_GREY, TEAR_JUMP_PX
from openpano_ros.core.geometry.rig import Camera

SOURCES = ('measured', 'row', 'fallback', 'accepted')  # where a band pixel's depth came from
MEASURED, ROW, FALLBACK, ACCEPTED = range(len(SOURCES))
MEMBRANE_ITERATIONS = 30  # 3x3 means of a membrane fill: enough for regions a few pixels wide


class FlowPreset(NamedTuple):
    """A DIS optical flow: OpenCV's preset and what is changed from it (None: the preset's own)."""

    base: int
    finest_scale: int | None = None
    variational_iterations: int | None = None
    patch_stride: int | None = None


# DIS optical flow presets: OpenCV's; 'fine', medium refined down to full resolution (finest scale 0;
# OpenCV's stop at half), measured before the photometric refinement existed with `openpano
# evaluate`-style runs at 640x320: true-geometry P90 1.14 -> 0.60 px (near), 1.00 -> 0.41 (indoor),
# 1.55 -> 1.07 (low_flight), for 10-60 % more CPU per estimate; and 'fine_fast', 'fine' without the
# variational refinement and with patches every 4 instead of 3 px: DIS at 40 % of 'fine''s CPU, an
# estimate at 72-89 %, and with the photometric refinement after it Flow P90 -5 to +19 % of 'fine''s
# (benchmarks.md, session 29).
FLOW_PRESETS = {'ultrafast': FlowPreset(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST),
                'fast': FlowPreset(cv2.DISOPTICAL_FLOW_PRESET_FAST),
                'medium': FlowPreset(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM),
                'fine': FlowPreset(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, finest_scale=0),
                'fine_fast': FlowPreset(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, finest_scale=0, variational_iterations=0,
                                        patch_stride=4)}


def dis_flow(preset: str) -> cv2.DISOpticalFlow:
    """An OpenCV DIS optical flow of one of FLOW_PRESETS."""
    base, finest_scale, variational_iterations, patch_stride = FLOW_PRESETS[preset]
    flow = cv2.DISOpticalFlow.create(base)
    if finest_scale is not None:
        flow.setFinestScale(finest_scale)
    if variational_iterations is not None:
        flow.setVariationalRefinementIterations(variational_iterations)
    if patch_stride is not None:
        flow.setPatchStride(patch_stride)
    return flow


@dataclass(frozen=True)
class DepthParams:
    """Settings of the depth-aligned bands; pixel lengths at 1280 ERP columns (scaled to the flow grid)."""

    depth_every: int = 5  # groups between estimates (at least; they ride on the radius job)
    measure_every: int = 4  # an overlap's estimate measures afresh (DIS flow, triangulation, calibration check)
    # at least every k-th time; in between it refines the accepted map carried to the group's pose (1: always)...
    refine_motion_m: float = 0.1  # ... where the rig's pose is known and it moved at most this far since that
    # map's estimate (benchmarks.md, session 23: refined maps lose accuracy on a rig at 3 m/s)
    half_width_px: float = 84.0  # depth band: the depth warp holds over the paper's 72 px half-band...
    transition_px: float = 12.0  # ... and joins the 30 m base over the 12 px beyond it
    flow_width: int = 640  # ERP width of the grid the depth map is computed (and refined) on...
    match_width: int = 0  # ... and of the grid its correspondence (DIS flow, triangulation, filtering) is
    # computed on, at most flow_width (0: flow_width; a 640-wide flow under a 960-wide depth grid costs ~30 % less
    # CPU but near's Flow P90 0.42 -> 0.46 px at 1280x640)
    flow_preset: str = 'fine'  # DIS optical flow preset: ultrafast | fast | medium | fine | fine_fast (FLOW_PRESETS)
    search_margin_px: float = 48.0  # columns beyond the half-band the flow may reach
    border_px: float = 12.0  # flow within this many columns of the flow band's edges is not trusted (on the side
    # near points' flow points to: search_margin_px)
    fb_tolerance_px: float = 0.5  # forward-backward disagreement of full confidence loss
    photo_tolerance: float = 24.0  # mean |normalized grey difference| after the flow of full confidence loss
    texture_min: float = 0.4  # RMS grey gradient (levels / px) along the epipolar line: below, no texture
    texture_full: float = 1.5  # ... and above which its texture is fully trusted
    min_confidence: float = 0.3  # a measured pixel below this does not count as confident
    filter_radius_px: float = 3.0  # guided filter window radius
    filter_eps: float = 0.02  # guided filter regularization (normalized grey units squared)
    row_sigma_px: float = 6.0  # vertical smoothing of the row profiles
    scan_reach_px: float = 48.0  # an unconfident pixel takes the farther of the nearest confident ones in its row
    # within this many columns
    row_support: float = 0.5  # summed confidence a smoothed row profile needs
    prior_weight: float = 0.15  # weight of the row profile / fallback against a filtered measurement
    resample_iterations: int = 3
    refine_steps: int = 4  # photometric refinement: hypotheses on each side of the estimate (0: none)...
    refine_span: float = 0.1  # ... spread over this relative inverse-depth change
    refine_window_px: float = 4.0  # Gaussian sigma of the cost window...
    refine_shift_px: float = 4.0  # ... also centred this far left, right, above and below (shiftable windows; 0: not)
    refine_highpass_px: float = 6.0  # Gaussian sigma of the log-intensity high-pass (gains and vignetting removed)
    refine_min_contrast: float = 1e-4  # cost rise over the sweep (squared log intensity) below which a pixel stays
    # (also the least cost gain of the search and the propagation)
    refine_median: int = 5  # the refined map's median filter on the flow grid (3 or 5; 0: none): lone outliers go
    search_depths: int = 17  # before the refinement, inverse depths over the depth range searched (0: none)...
    search_gain: float = 0.5  # ... whose least cost replaces the estimate where below this fraction of its cost
    search_distinct: float = 0.5  # ... and below this fraction of the median cost over the search
    search_step: int = 2  # ... its costs on every this many rows and columns (coarse to fine; 1: all)
    propagate_px: tuple[float, ...] = (8.0, 4.0, 2.0)  # then each pixel tries the depths of the pixels this far left
    # and right, in turn (none: no propagation)...
    propagate_vertical_px: tuple[float, ...] = (4.0,)  # ... and this far above and below...
    propagate_gain: float = 0.9  # ... and takes one whose cost is below this fraction of its own
    side_tolerance: float = 0.15  # relative inverse-depth difference within which the two cameras' estimates agree
    flat_filter_px: float = 4.0  # steps that would tear a layer where the image is flat: filtered edge-aware over
    # this radius, guided by the image the map shows (0: none)...
    flat_filter_eps: float = 0.002  # ... its regularization (grey / 255 squared): image steps below ~0.045 are flat
    flat_gradient: float = 3.0  # ... where the image's gradient is below this (grey levels per flow-grid px)
    tear_guard: int = 12  # passes over the settled and the carried maps smoothing them where a band patch would
    # tear (0: none): where its source point steps between neighbouring output pixels, beyond the base layer's
    # step, by more than...
    tear_jump_px: float = TEAR_JUMP_PX  # ... this many source pixels while...
    tear_edge_grey: float = TEAR_EDGE_GREY  # ... its image's gradient is below this (grey levels per source pixel)
    # at both (core.formation.tear_rule, the rule evaluate's tear measure applies),
    tear_fill_px: float = 2.0  # ... the map is filled as a membrane over the pixels within this many output
    # pixels of the step (the step spread over them, none made at their border) where an image is flat...
    tear_fill_textured_after: int = 2  # ... and, from this pass on, over the textured ones there too: a step
    # between textured pixels across a flat strip too narrow to spread it tears however often the strip is
    # filled (>= tear_guard: never)...
    tear_fill_wide_px: float = 4.0  # ... and from pass `tear_fill_wide_after` on within this many pixels (at 1280
    tear_fill_wide_after: int = 3  # columns) where wider: a crease of a steep map (a ramp that stops) needs room
    # to bend (>= tear_guard: never)
    calibration_tolerance_deg: float = 0.75  # the overlap keeps its radius where the confident matches lie
    # farther than this from their epipolar lines (median): the calibration is off
    smoothing: float = 0.5  # weight of a new estimate in the temporal blend
    scene_change: float = 0.25  # relative inverse-depth change of a confident pixel that counts as moved
    scene_change_fraction: float = 0.3  # share of moved confident pixels that takes the estimate at once

    def __post_init__(self) -> None:
        if self.depth_every < 1:
            raise ValueError(f'depth_every must be >= 1, got {self.depth_every}')
        if not 0.0 < self.smoothing <= 1.0:
            raise ValueError(f'smoothing must be in (0, 1], got {self.smoothing}')
        if self.flow_width < 64 or not (self.match_width == 0 or self.match_width >= 64):
            raise ValueError(f'flow_width must be >= 64 and match_width 0 or >= 64, got {self.flow_width}, '
                             f'{self.match_width}')
        if (self.search_depths < 0 or self.search_depths == 1 or self.search_gain <= 0 or self.search_distinct <= 0
                or self.search_step < 1):
            raise ValueError(f'search_depths must be 0 or >= 2, search_gain, search_distinct > 0 and search_step >= 1, '
                             f'got {self.search_depths}, {self.search_gain}, {self.search_distinct}, '
                             f'{self.search_step}')
        if self.refine_steps < 0 or not 0.0 < self.refine_span < 1.0 or self.refine_median not in (0, 3, 5):
            raise ValueError(f'refine_steps must be >= 0, refine_span in (0, 1) and refine_median 0, 3 or 5, got '
                             f'{self.refine_steps}, {self.refine_span}, {self.refine_median}')
        if any(r <= 0 for r in self.propagate_px + self.propagate_vertical_px) or not 0.0 < self.propagate_gain <= 1.0:
            raise ValueError(f'propagate_px and propagate_vertical_px must be > 0 and propagate_gain in (0, 1], got '
                             f'{self.propagate_px}, {self.propagate_vertical_px}, {self.propagate_gain}')
        if self.measure_every < 1 or self.refine_motion_m < 0:
            raise ValueError(f'measure_every must be >= 1 and refine_motion_m >= 0, got {self.measure_every}, '
                             f'{self.refine_motion_m}')
        if self.flow_preset not in FLOW_PRESETS:
            raise ValueError(f'flow_preset must be one of {", ".join(FLOW_PRESETS)}, got {self.flow_preset!r}')


def depth_params(settings: Mapping[str, Any], base: DepthParams = DepthParams()) -> DepthParams:
    """`base` with the stitcher settings' depth entries (core.pipeline.settings: depth_every,
    depth_measure_every, depth_flow_width, depth_flow_preset, depth_refine_steps, depth_smoothing)."""
    return replace(base, depth_every=int(settings['depth_every']), measure_every=int(settings['depth_measure_every']),
                   flow_width=int(settings['depth_flow_width']),
                   flow_preset=str(settings['depth_flow_preset']), refine_steps=int(settings['depth_refine_steps']),
                   smoothing=float(settings['depth_smoothing']))


# ------------------------------------------------------------------------------ geometry helpers
def project_body_points(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Delivered-image maps (x, y float32) and validity of body-frame points (..., 3) in a camera
    (field of view, image bounds, mask; an upside-down camera's pixels are turned)."""
    shape = points.shape[:-1]
    flat = points.reshape(-1, 3)
    uv, valid = camera.model.project(cv2.transform(flat[:, None, :], camera.T_cam_body[:3]).reshape(-1, 3))
    valid &= camera.model.in_image(uv)
    if camera.mask is not None:
        iu = np.clip(np.rint(uv[:, 0]).astype(int), 0, camera.width - 1)
        iv = np.clip(np.rint(uv[:, 1]).astype(int), 0, camera.height - 1)
        valid &= camera.mask[iv, iu]
    if camera.upside_down:
        uv = np.array([camera.width - 1, camera.height - 1]) - uv
    mapx = np.where(valid, uv[:, 0], -10.0).astype(np.float32).reshape(shape)
    mapy = np.where(valid, uv[:, 1], -10.0).astype(np.float32).reshape(shape)
    return mapx, mapy, valid.reshape(shape)


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def normalized_grey(image: np.ndarray, sigma: float) -> np.ndarray:
    """uint8 local-contrast normalization of a grey band (gains and vignetting removed)."""
    g = image.astype(np.float32)
    mean = cv2.GaussianBlur(g, (0, 0), sigma)
    dev = g - mean
    spread = np.sqrt(cv2.GaussianBlur(dev * dev, (0, 0), sigma))
    return np.clip(128.0 + 48.0 * dev / (spread + 2.0), 0, 255).astype(np.uint8)


def epipolar_texture(grey: np.ndarray, direction: np.ndarray, window: tuple[int, int]) -> np.ndarray:
    """RMS grey gradient (levels / px) along the epipolar `direction` (..., 2 unit (x, y)): what
    fixes a match's position along the line it slides on with depth. An edge across that line
    (vertical, for cameras side by side) fixes it; one along it, or a uniform area, does not."""
    gx = cv2.Sobel(grey.astype(np.float32), cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(grey.astype(np.float32), cv2.CV_32F, 0, 1, ksize=3) / 8.0
    along: np.ndarray = gx * direction[..., 0] + gy * direction[..., 1]
    return np.sqrt(np.maximum(cv2.boxFilter(along * along, cv2.CV_32F, window), 0))


def log_grey(grey: np.ndarray) -> np.ndarray:
    """log(1 + grey), float32 (OpenCV's vectorized log)."""
    return cv2.log(grey.astype(np.float32) + 1.0)


@dataclass(frozen=True)
class PhotometricCost:
    """Windowed squared difference of two band samples' log-intensity high-passes (flow-grid px)."""

    window: float  # Gaussian sigma of the cost window
    highpass: float  # Gaussian sigma of the log-intensity high-pass
    shift: int = 0  # also the windows centred this far left, right, above and below: the least wins
    logged: bool = False  # the samples are log intensities already (log_grey)

    def __call__(self, a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """The cost of every pixel (`weight`: 1 where both samples are valid). With a shift the
        windows are shiftable: one that leaves an occluding edge wins, so an occluder's depth does
        not spread over the background beside it."""
        return self.of_difference(a - b if self.logged else log_grey(a) - log_grey(b), weight)

    def of_difference(self, difference: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """The cost from the difference of the two samples' log intensities (the high-pass is linear:
        that of the difference is the difference of the high-passes)."""
        difference = difference - cv2.GaussianBlur(difference, (0, 0), self.highpass)
        cost = cv2.GaussianBlur(weight * difference * difference, (0, 0), self.window)
        if not self.shift:
            return cost
        k = self.shift
        cross = np.zeros((2 * k + 1, 2 * k + 1), np.uint8)
        cross[k, ::k] = cross[::k, k] = 1  # the centre and the four shifted window centres
        return cv2.erode(cost, cross, borderType=cv2.BORDER_REPLICATE)


def depth_search(costs: np.ndarray, depths: np.ndarray, s0: np.ndarray, cost0: np.ndarray, gain: float,
                 distinct: float, min_contrast: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the inverse depth of `depths` (K,) whose cost (`costs` (K, H, W), inf where a
    camera does not see the point) is least, where that minimum is well below the cost `cost0` of
    s0 (< gain x, and lower by more than `min_contrast`: on blank images every cost is rounding
    noise) and stands out of the sweep (< distinct x its median), else s0; and where it was taken."""
    best = np.argmin(costs, axis=0)
    least = np.take_along_axis(costs, best[None], 0)[0]
    median = np.partition(costs, len(costs) // 2, axis=0)[len(costs) // 2]  # the upper median: cheaper
    taken = (np.isfinite(least) & (least < gain * cost0) & (least + min_contrast < cost0)
             & (least < distinct * median))
    return np.where(taken, depths[best], s0).astype(np.float32), taken


def propagate(cost_at: Callable[[np.ndarray], np.ndarray], s: np.ndarray, shifts, gain: float,
              min_contrast: float) -> np.ndarray:
    """Each pixel's inverse depth replaced by a neighbour's (the pixel `shifts` (dy, dx) away, in turn)
    where the photometric cost `cost_at(map)` of the shifted map is below `gain` x its own (and lower
    by at least `min_contrast`): a depth right on one side of an occluding edge spreads to the
    pixels of that side that were wrong."""
    current = cost_at(s)
    for dy, dx in shifts:
        candidate = shifted(s, dy, dx)
        cost = cost_at(candidate)
        better = (cost < gain * current) & (cost + min_contrast < current)
        s = np.where(better, candidate, s)
        current = np.where(better, cost, current)
    return s


def shifted(values: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """values[y - dy, x - dx] (edges replicated)."""
    h, w = values.shape
    rows = np.clip(np.arange(h) - dy, 0, h - 1)
    cols = np.clip(np.arange(w) - dx, 0, w - 1)
    return values[rows[:, None], cols[None, :]]


def sweep_refine(sample_pair: Callable[[float], tuple[np.ndarray, np.ndarray]], s0: np.ndarray, valid: np.ndarray,
                 steps: int, span: float, cost: PhotometricCost, min_contrast: float) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's inverse depth s0 moved to the minimum of the photometric cost along its ray.

    `sample_pair(rel)` gives the two cameras' grey samples of the points at s0 * (1 + rel). For
    2 * steps + 1 values of rel over [-span, span] `cost` compares them, computed on the band so
    both cameras are compared at the same sampling; the minimum is located to a fraction of a step
    by a parabola. Pixels whose minimum is at either end of the sweep, whose cost rises by less than
    `min_contrast` over it (no texture along the ray's path), or invalid, keep s0.
    Returns the refined inverse depth and where it moved."""
    rels = np.linspace(-span, span, 2 * steps + 1)
    weight = valid.astype(np.float32)
    costs = np.stack([cost(*sample_pair(float(rel)), weight) for rel in rels])
    best = np.argmin(costs, axis=0)
    inner = np.clip(best, 1, len(rels) - 2)
    before, at, after = (np.take_along_axis(costs, (inner + d)[None], 0)[0] for d in (-1, 0, 1))
    curvature = before + after - 2 * at
    offset = np.where(curvature > 0, 0.5 * (before - after) / np.where(curvature > 0, curvature, 1.0), 0.0)
    moved = valid & (best == inner) & (curvature > 0) & (costs.max(axis=0) - at > min_contrast)
    rel = rels[inner] + np.clip(offset, -1, 1) * (rels[1] - rels[0])
    return np.where(moved, s0 * (1 + rel), s0).astype(np.float32), moved


def combine_sides(a: OverlapDepth, b: OverlapDepth, tolerance: float, min_confidence: float) -> OverlapDepth:
    """The two cameras' estimates of one band: where they agree (relative inverse-depth difference
    within `tolerance`) their confidence-weighted mean; where they disagree the farther one when it
    is confident (next to an occluder the camera that cannot see the background reports the
    occluder: the other camera's farther surface is what the body ray sees), else the weighted mean."""
    s_a, s_b, w_a, w_b = a.inverse_depth, b.inverse_depth, a.confidence, b.confidence
    total = w_a + w_b
    mean = np.where(total > 1e-6, (w_a * s_a + w_b * s_b) / np.maximum(total, 1e-6), 0.5 * (s_a + s_b))
    a_farther = s_a <= s_b
    far, far_conf = np.where(a_farther, s_a, s_b), np.where(a_farther, w_a, w_b)
    agree = np.abs(s_a - s_b) <= tolerance * np.maximum(s_a, s_b)
    take_far = ~agree & (far_conf >= min_confidence)
    inverse = np.where(take_far, far, mean).astype(np.float32)
    confidence = np.where(take_far, far_conf, np.maximum(w_a, w_b)).astype(np.float32)
    return OverlapDepth(inverse, confidence, np.minimum(a.source, b.source))


def occlusion_fill(values: np.ndarray, reach: int) -> np.ndarray:
    """Per row, each NaN pixel takes the farther (smaller inverse depth) of the nearest values to
    its left and right within `reach` columns (one of them where only one is that near; NaN where
    none is): the pixels a camera sees beside an occluder but its partner cannot belong to the
    background behind it, not to the occluder."""
    height, width = values.shape
    known = ~np.isnan(values)
    columns = np.broadcast_to(np.arange(width), values.shape)
    left = np.maximum.accumulate(np.where(known, columns, -1), axis=1)
    right = np.minimum.accumulate(np.where(known, columns, width)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(height)[:, None]
    near_left = (left >= 0) & (columns - left <= reach)
    near_right = (right < width) & (right - columns <= reach)
    from_left = np.where(near_left, values[rows, np.clip(left, 0, width - 1)], np.inf)
    from_right = np.where(near_right, values[rows, np.clip(right, 0, width - 1)], np.inf)
    fill = np.minimum(from_left, from_right)
    return np.where(known, values, np.where(np.isinf(fill), np.nan, fill)).astype(np.float32)


def membrane_fill(values: np.ndarray, region: np.ndarray, iterations: int = MEMBRANE_ITERATIONS) -> np.ndarray:
    """float32 `values` (H, W) with the pixels of `region` replaced by repeated 3x3 means (the
    others fixed): towards the smoothest surface between the values around the region, so a step
    inside it is spread over its width and its border gets no new one (a blur pasted into a
    region steps where the region ends)."""
    out = values.astype(np.float32)
    rows, columns = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    if not len(rows):
        return out
    box = (slice(max(rows[0] - 1, 0), rows[-1] + 2), slice(max(columns[0] - 1, 0), columns[-1] + 2))
    inner, part = region[box], out[box].copy()
    for _ in range(iterations):
        part = np.where(inner, cv2.blur(part, (3, 3), borderType=cv2.BORDER_REPLICATE), part)
    out[box] = part
    return out


def weighted_guided_filter(guide: np.ndarray, values: np.ndarray, weights: np.ndarray, radius: int,
                           eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Edge-aware smoothing of `values` with confidence `weights`: in every window the weighted
    least-squares line values ~ a * guide + b, averaged over the windows covering a pixel
    (He et al.'s guided filter with weights). Returns the filtered values and the mean weight."""
    size = (2 * radius + 1, 2 * radius + 1)

    def box(x):
        return cv2.boxFilter(x, cv2.CV_32F, size, borderType=cv2.BORDER_REFLECT)

    w = weights.astype(np.float32)
    sum_w = box(w) + 1e-6
    mean_i = box(w * guide) / sum_w
    mean_v = box(w * values) / sum_w
    var_i = box(w * guide * guide) / sum_w - mean_i * mean_i
    cov = box(w * guide * values) / sum_w - mean_i * mean_v
    a = cov / (np.maximum(var_i, 0) + eps)
    b = mean_v - a * mean_i
    support = box(sum_w)  # windows with more confidence count more
    out = (box(a * sum_w) * guide + box(b * sum_w)) / support
    return out, sum_w


def row_profile(values: np.ndarray, weights: np.ndarray, low: float, high: float, sigma: float,
                min_support: float, bins: int = 128) -> tuple[np.ndarray, bool]:
    """Per row: the confidence-weighted median of `values` (within [low, high]) over a Gaussian
    window of rows (`sigma`), from per-row weighted histograms smoothed over rows, so a few
    wrong rows do not move it. Rows whose smoothed support stays below `min_support` are
    interpolated linearly between the nearest supported rows above and below (beyond the last
    one: its value), so an untextured stretch of wall, floor or sky follows its textured
    neighbours. Returns the profile (H,) and whether any row had support."""
    height = len(values)
    index = np.clip(((values - low) / (high - low) * bins).astype(np.int64), 0, bins - 1)
    flat = (np.arange(height)[:, None] * bins + index).ravel()
    histograms = np.bincount(flat, weights.ravel(), height * bins).reshape(height, bins).astype(np.float32)
    kernel = cv2.getGaussianKernel(int(6 * sigma) | 1, sigma)
    histograms = np.maximum(cv2.filter2D(histograms, -1, kernel, borderType=cv2.BORDER_CONSTANT), 0)
    cum = np.cumsum(histograms, axis=1)
    support = cum[:, -1]
    rows = np.flatnonzero(support >= min_support)
    if not rows.size:
        return np.zeros(height, np.float32), False
    cum, half = cum[rows], 0.5 * support[rows, None]
    k = np.argmax(cum >= half, axis=1)
    below = np.where(k > 0, cum[np.arange(len(rows)), k - 1], 0.0)
    inside = (half[:, 0] - below) / np.maximum(histograms[rows, k], 1e-9)  # within the median's bin
    median = low + (k + inside) * (high - low) / bins
    return np.interp(np.arange(height), rows, median).astype(np.float32), True


@dataclass(frozen=True, eq=False)
class OverlapDepth:
    """One overlap's estimate on the output band: inverse depth (1/m), confidence, source, counts."""

    inverse_depth: np.ndarray  # (H, Wb) float32
    confidence: np.ndarray  # (H, Wb) float32 in [0, 1]
    source: np.ndarray  # (H, Wb) uint8 index into SOURCES
    fast: bool = False  # the temporal blend took it at once (scene change)
    across_px: float = 0.0  # median distance of the measurement's matches from their epipolar lines (flow-grid px)
    calibrated: bool = True  # False: the matches left the epipolar lines (the map is the fallback radius)
