"""Depth-aligned overlap bands: per-pixel depth inside every overlap band (method `depth`).

For every overlap p (cameras `left`, `right`) a state job, off the render path:
1. samples both cameras' 30 m projections over the band plus a search margin on a flow grid
   (`flow_width` ERP columns, default 640, independent of the output ERP), grey, locally
   contrast-normalized so camera gains and vignetting do not matter;
2. computes dense correspondence left -> right and right -> left (OpenCV DIS optical flow); each
   camera's pixels get a confidence: forward-backward consistency, photometric residual after the
   flow, texture along the epipolar line (an edge across it fixes the depth, one along it does
   not), and none where the patch or the true match of a near point leaves the flow band;
3. triangulates every correspondence of each camera with the rig geometry (the two camera rays
   from their own optical centres, midpoint of closest approach): inverse depth 1/|P| from the
   body origin, clamped to the bank's range, one field per camera over its 30 m layer;
4. filters each field edge-aware (confidence-weighted guided filter); an unconfident pixel takes
   the farther of the nearest confident pixels in its row (beside an occluder a camera sees the
   background its partner cannot), else the row profile: the weighted median over neighbouring
   rows of both fields, interpolated across untextured rows; the overlap's radius where no row has
   support;
5. resamples each field onto the body ray of every band pixel through its own camera centre
   (fixed point, `resample_iterations`, through a table of where each camera sees a ray's point
   at a range of inverse depths), and combines the two: their mean where they agree, the farther
   where they disagree and it is confident (per-camera visibility at occlusions); then refines the
   result photometrically on both cameras' source images: a search over the bank's range replaces
   it where another depth fits clearly better, and a +-10 % sweep along each ray finds the cost
   minimum to a fraction of a step (core.formation.depth_field.depth_search, sweep_refine; the
   cost windows are shiftable, so an occluder's depth does not spread beside it), and a 5x5 median
   removes the lone outliers left;
6. smooths the map over time in inverse depth against the accepted map (a blend; a scene change,
   many confident pixels moving by more than `scene_change`, is taken at once, and so is every pixel
   where the new map fits this group's images clearly better than the accepted one) and composes each
   camera's band remap from it on the flow grid, interpolated to the output band and joined to the
   30 m base by the band's raised-cosine transition (as `overlap_bands`), so a group still costs
   one remap per camera.

The render side accepts the result tagged with its source group (`DepthFormation.accept`) and
pastes the composed band tables into the layers; seams and two-band fusion then run on them.
A depth job of its own (next to the radius and exposure jobs) estimates the overlaps whose last
estimate is `depth_every` groups old (radius candidates stay the fallback and the mesh is off).
Where groups carry the rig's pose, a transport job carries the accepted maps from their
estimates' poses to the pose predicted for the group that accepts it, per pixel only where the
moved map fits the newest group's images no worse than the unmoved one (what rides with the rig,
or a wrong pose, keeps its place); an estimate is blended against the accepted map carried to
its own pose.

Longer than most modules (~800 lines): the estimate (steps 1-5), its state jobs and the formation
that accepts them are one method; the numeric helpers are in core.formation.depth_field.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from openpano_ros.core.formation.depth_field import (FALLBACK, MEASURED, ROW, DepthParams, OverlapDepth,
                                                    PhotometricCost, combine_sides, depth_search, dis_flow,
                                                    epipolar_texture, normalized_grey, occlusion_fill,
                                                    project_body_points, propagate, row_profile, sweep_refine,
                                                    triangulate, unit, weighted_guided_filter)
from openpano_ros.core.formation.formations import FormationParams, MethodSpec, SeamFormation, StateJob, kept
from openpano_ros.core.formation.overlap_bands import BandParams, band_profile, compose_layer
from openpano_ros.core.formation.radius_selection import gray, sphere_intersection
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px, wrapped_column_delta
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, Layer, Overlap, ProjectionBank
from openpano_ros.core.geometry.rig import Camera, Rig
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.core.pipeline.job_process import PortableJob
from openpano_ros.core.pipeline.scheduler import Group

RESAMPLE_DEPTHS = 33  # inverse depths of the resampling table (linear between them: < 0.01 px off)
REFINE_DELTA = 0.01  # relative inverse-depth step of the refinement's linear maps
PROPAGATE_CHANGE = 0.002  # relative inverse-depth change below which propagation's candidates reuse the maps
REFINE_BLUR = 0.9  # Gaussian sigma (source pixels per flow-grid pixel) the refinement's images are blurred by
BETTER_FIT = 0.8  # a new map's pixels whose cost is below this share of the accepted map's are taken at once
CARRY_MIN_DEG, CARRY_MIN_M = 0.05, 0.002  # smaller rig motions since an estimate leave its map where it is


# ------------------------------------------------------------------------------ per overlap geometry
@dataclass(frozen=True, eq=False)
class _FlowBand:
    """The flow-grid region of one overlap: the left and right 30 m maps and the left rays."""

    start: int  # first flow-grid column (wrapped)
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]  # left, right (x, y)
    valid: np.ndarray  # (Hf, Wb) both cameras see it
    rays: tuple[np.ndarray, np.ndarray]  # (Hf, Wb, 3) left, right camera rays (body frame, from their centres)
    near_shift: float  # the column shift (sign) of near points from the left to the right layer
    magnification: tuple[float, float]  # left, right: median source pixels per flow-grid pixel over the band
    epipolar: tuple[np.ndarray, np.ndarray]  # (Hf, Wb, 2) left, right: unit direction a match slides along with depth


def layer_pixels(grid: ErpGrid, centre: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 2) pixels of `grid` where the 30 m layer of a camera at `centre` shows body points (..., 3)."""
    return grid.pixels(sphere_intersection(centre, unit(points - centre), BASE_RADIUS_M)[0])


def _sampled(grey: np.ndarray, mapx: np.ndarray, mapy: np.ndarray) -> np.ndarray:
    return cv2.remap(grey, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _reprojected(camera: Camera, maps: tuple[np.ndarray, np.ndarray, np.ndarray], where: np.ndarray,
                 points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`project_body_points` maps (x, y, valid) with the pixels `where` projected anew from `points` (N, 3)."""
    if not where.any():
        return maps
    x, y, valid = (a.copy() for a in maps)
    x[where], y[where], valid[where] = project_body_points(camera, points)
    return x, y, valid


def _magnification(mapx: np.ndarray, mapy: np.ndarray, valid: np.ndarray) -> float:
    """Median length (source pixels) of one grid step along the band's rows over valid pixels."""
    step = np.hypot(np.diff(mapx, axis=1), np.diff(mapy, axis=1))[valid[:, 1:] & valid[:, :-1]]
    return float(np.median(step)) if step.size else 1.0


class GreyViews:
    """One group's images as the depth estimate reads them: per camera its grey and blurred copies
    of it, each computed once (a camera serves two overlaps)."""

    def __init__(self, images: Sequence[np.ndarray]) -> None:
        self.images = images
        self._greys: dict[int, np.ndarray] = {}
        self._blurred: dict[tuple[int, float], np.ndarray] = {}

    def grey(self, camera: int) -> np.ndarray:
        """uint8 grey of a camera's image."""
        if camera not in self._greys:
            self._greys[camera] = gray(self.images[camera])
        return self._greys[camera]

    def blurred(self, camera: int, sigma: float) -> np.ndarray:
        """float32 grey blurred by a Gaussian of `sigma` pixels."""
        key = (camera, round(sigma, 2))
        if key not in self._blurred:
            self._blurred[key] = cv2.GaussianBlur(self.grey(camera).astype(np.float32), (0, 0), sigma)
        return self._blurred[key]


def grey_views(images: Sequence[np.ndarray] | GreyViews) -> GreyViews:
    return images if isinstance(images, GreyViews) else GreyViews(images)


class SeenTable:
    """Where (flow-band column, row) one camera sees the point at inverse depth s on each of the
    band's body rays: tabled at `RESAMPLE_DEPTHS` values of s over the range and interpolated
    linearly, exactly (on the 30 m sphere) for the rays where the table is off by more than
    0.01 px between its depths (near the poles, where longitude changes fast). Columns are unwrapped
    to within half a turn of the band's middle."""

    def __init__(self, centre: np.ndarray, start: int, middle: float, grid: ErpGrid, s_range: tuple[float, float],
                 rays: np.ndarray) -> None:
        self.centre, self.start, self.middle, self.grid = centre, start, middle, grid
        self.s_min, self.s_max = s_range
        flat = rays.reshape(-1, 3)
        depths = np.linspace(self.s_min, self.s_max, RESAMPLE_DEPTHS)
        self.table = np.stack([self.exact(flat, np.full(len(flat), d)) for d in depths]).astype(np.float32)
        midpoints = np.stack([self.exact(flat, np.full(len(flat), d)) for d in (depths[:-1] + depths[1:]) / 2])
        off = np.abs(midpoints - 0.5 * (self.table[:-1] + self.table[1:])).max(axis=(0, 2))
        self.exact_index = np.flatnonzero(off > 0.01)
        self.exact_rays = flat[self.exact_index]
        self.shape = rays.shape[:2]

    def exact(self, rays: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(N, 2) coordinates for rays (N, 3) at inverse depths s (N,)."""
        pix = layer_pixels(self.grid, self.centre, rays / s[:, None])
        pix[:, 0] = wrapped_column_delta(pix[:, 0], self.start + self.middle, self.grid.width) + self.middle
        return pix

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Remap maps (x, y float32, the band's shape) at inverse depths s (the band's shape)."""
        s = np.clip(s, self.s_min, self.s_max).reshape(-1)
        position = (s - self.s_min) * ((len(self.table) - 1) / (self.s_max - self.s_min))
        below = np.minimum(position.astype(np.intp), len(self.table) - 2)
        frac = (position - below)[:, None]
        index = np.arange(len(s))
        pix = (1 - frac) * self.table[below, index] + frac * self.table[below + 1, index]
        pix[self.exact_index] = self.exact(self.exact_rays, s[self.exact_index])
        return (np.ascontiguousarray(pix[:, 0].reshape(self.shape), np.float32),
                np.ascontiguousarray(pix[:, 1].reshape(self.shape), np.float32))


@dataclass(frozen=True, eq=False)
class _OutputBand:
    """The output-grid band of one overlap: columns, transition weights, ERP rays, base maps."""

    columns: np.ndarray  # (Wb,) output ERP columns
    beta: np.ndarray  # (1, Wb) weight of the depth warp (1 inside, raised cosine to 0)
    rays: np.ndarray  # (H, Wb, 3) body rays
    base: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]  # camera -> 30 m (x, y, valid)
    coarse_columns: np.ndarray  # (Wf,) flow-grid columns of the band on the flow grid
    coarse_rays: np.ndarray  # (Hf, Wf, 3) their body rays (where depth is resampled)
    upsample: tuple[np.ndarray, np.ndarray]  # (H, Wb) flow-grid band coordinates of the output band pixels
    seen_at: tuple[SeenTable, SeenTable]  # left, right: where that camera sees the point of each coarse ray
    search_depths: np.ndarray  # (K,) the inverse depths of the photometric search
    search_maps: tuple[list, list]  # left, right: per search depth the camera's (x, y, valid) of the coarse rays


@dataclass(frozen=True, eq=False)
class BandPatch:
    """A camera's composed band: fixed-point remap tables and validity over `columns`."""

    columns: np.ndarray
    map1: np.ndarray
    map2: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True, eq=False)
class DepthResult:
    """A depth job's output: the smoothed maps and the composed bands of its overlaps."""

    source_index: int
    depths: dict[int, OverlapDepth]
    patches: dict[tuple[int, int], BandPatch]  # (overlap, camera) -> composed band
    cpu_s: float = float('nan')  # CPU seconds of the estimate
    pose: Pose | None = None  # the rig's pose at the source group


@dataclass(frozen=True, eq=False)
class TransportResult:
    """A transport job's output: the composed bands of the accepted maps carried to a later pose."""

    source_index: int
    based_on: dict[int, int]  # overlap -> source group of the estimate it carried
    patches: dict[tuple[int, int], BandPatch]
    cpu_s: float = float('nan')


class DepthEstimator:
    """Per-pixel band depth of a rig on an ERP grid; pickles as its recipe (rebuilt once per process)."""

    def __init__(self, rig: Rig, grid: ErpGrid, overlaps: Sequence[Overlap], depth_range: tuple[float, float],
                 params: DepthParams = DepthParams()) -> None:
        self.rig, self.grid, self.overlaps = rig, grid, tuple(overlaps)
        self.depth_range, self.params = (float(depth_range[0]), float(depth_range[1])), params
        self.bands = BandParams(params.half_width_px, params.transition_px)
        self.s_min, self.s_max = 1.0 / self.depth_range[1], 1.0 / self.depth_range[0]
        height = max(2, round(params.flow_width * grid.height / grid.width))
        self.flow_grid = ErpGrid(params.flow_width, height, grid.vertical_span)
        self.flow_scale = params.flow_width / grid.width
        self._flow_bands: dict[int, _FlowBand] = {}
        self._output_bands: dict[int, _OutputBand] = {}

    def __reduce__(self):
        return rebuilt_depth_estimator, (self.rig, self.grid, self.overlaps, self.depth_range, self.params)

    # -- cached geometry --------------------------------------------------------------------------
    def _flow_px(self, pixels: float) -> float:
        return scaled_px(pixels, self.flow_grid.width)

    def flow_band(self, overlap: Overlap) -> _FlowBand:
        if overlap.index not in self._flow_bands:
            fg = self.flow_grid
            half = self._flow_px(self.bands.half_width_px + self.params.search_margin_px)
            columns = band_columns(overlap.centre_column * self.flow_scale, half, fg.width)
            u, v = np.meshgrid(columns, np.arange(fg.height))
            rays = fg.rays()[v, u]
            maps, valid, own_rays = [], np.ones(u.shape, bool), []
            points = rays * BASE_RADIUS_M
            for camera_index in (overlap.left, overlap.right):
                camera = self.rig.cameras[camera_index]
                mapx, mapy, ok = project_body_points(camera, points)
                maps.append((mapx, mapy))
                valid &= ok
                own_rays.append(unit(points - camera.center_body).astype(np.float32))
            magnification = tuple(_magnification(mapx, mapy, valid) for mapx, mapy in maps)
            pair = [self.rig.cameras[c].center_body for c in (overlap.left, overlap.right)]
            epipolar = tuple(self._epipolar(pair[own], own_rays[own], pair[1 - own]) for own in (0, 1))
            self._flow_bands[overlap.index] = _FlowBand(int(columns[0]), tuple(maps), valid, tuple(own_rays),
                                                        self._near_shift(overlap), magnification, epipolar)
        return self._flow_bands[overlap.index]

    def _epipolar(self, centre: np.ndarray, rays: np.ndarray, other: np.ndarray) -> np.ndarray:
        """Unit flow-grid direction (x, y) along which the other camera's 30 m layer shows the
        points of these rays as their distance goes from the bank's farthest to its nearest (0, 0
        where it cannot)."""
        near, far = (layer_pixels(self.flow_grid, other, centre + d * rays) for d in self.depth_range)
        shift = near - far
        shift[..., 0] = wrapped_column_delta(near[..., 0], far[..., 0], self.flow_grid.width)
        with np.errstate(invalid='ignore'):
            return np.nan_to_num(unit(shift)).astype(np.float32)  # none where the rays miss the sphere

    def _near_shift(self, overlap: Overlap) -> float:
        """Sign of the flow of a point at the bank's nearest radius on the overlap's centre ray."""
        theta, _ = self.flow_grid.angles(overlap.centre_column * self.flow_scale, (self.flow_grid.height - 1) / 2)
        point = self.depth_range[0] * np.array([np.sin(theta), 0.0, np.cos(theta)])
        u_left, u_right = (self.flow_grid.pixels(point - self.rig.cameras[c].center_body)[0]
                           for c in (overlap.left, overlap.right))
        return float(np.sign(wrapped_column_delta(u_right, u_left, self.flow_grid.width)))

    def output_band(self, overlap: Overlap) -> _OutputBand:
        if overlap.index not in self._output_bands:
            width = self.grid.width
            columns = band_columns(overlap.centre_column, scaled_px(self.bands.half_width_px, width), width)
            beta = band_profile(columns, overlap.centre_column, width, self.bands).astype(np.float32)[None, :]
            rays = self.grid.rays()[:, columns]
            base = {c: project_body_points(self.rig.cameras[c], rays * BASE_RADIUS_M)
                    for c in (overlap.left, overlap.right)}
            fg = self.flow_grid
            half = self._flow_px(self.bands.half_width_px) + 1
            coarse = band_columns(overlap.centre_column * self.flow_scale, half, fg.width)
            up_x = np.mod(columns * self.flow_scale - coarse[0], fg.width).astype(np.float32)
            up_y = np.arange(self.grid.height, dtype=np.float32) * (fg.height - 1) / (self.grid.height - 1)
            shape = rays.shape[:2]
            upsample = (np.broadcast_to(up_x, shape).copy(), np.broadcast_to(up_y[:, None], shape).copy())
            coarse_rays = fg.rays()[:, coarse]
            pair = (overlap.left, overlap.right)
            seen_at = tuple(self._seen_at(overlap, camera, coarse_rays) for camera in pair)
            searched = self.params.search_depths if self.params.refine_steps else 0  # the search is the refinement's
            depths = np.linspace(self.s_min, self.s_max, searched).astype(np.float32)
            search = tuple([project_body_points(self.rig.cameras[c], coarse_rays / d) for d in depths] for c in pair)
            self._output_bands[overlap.index] = _OutputBand(columns, beta, rays, base, coarse, coarse_rays, upsample,
                                                            seen_at, depths, search)
        return self._output_bands[overlap.index]

    def _seen_at(self, overlap: Overlap, camera_index: int, rays: np.ndarray) -> SeenTable:
        """Where a camera sees the point at inverse depth s on each ray, tabled over s."""
        fb = self.flow_band(overlap)
        return SeenTable(self.rig.cameras[camera_index].center_body, fb.start, fb.valid.shape[1] / 2,
                         self.flow_grid, (self.s_min, self.s_max), rays)

    def prepare(self) -> None:
        """Build the cached geometry of every overlap (the tables take ~2 s at 1280x640, once)."""
        for overlap in self.overlaps:
            self.output_band(overlap)

    # -- estimation -------------------------------------------------------------------------------
    def measure(self, images: Sequence[np.ndarray] | GreyViews, overlap: Overlap,
                fallback_radius: float) -> OverlapDepth:
        """This group's inverse depth on the flow-grid band of one overlap (no temporal smoothing): a
        field per camera of the pair, each resampled through its own camera centre, then combined and
        refined photometrically. `images` are the group's images or its `GreyViews`."""
        views = grey_views(images)
        fb = self.flow_band(overlap)
        greys = [cv2.remap(views.grey(c), *fb.maps[k], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                 for k, c in enumerate((overlap.left, overlap.right))]
        s_fallback = 1.0 / float(np.clip(fallback_radius, *self.depth_range))
        fields = self._fields(greys, fb, overlap)
        p = self.params
        # one row profile of both cameras' fields (their rows nearly coincide: the baseline runs along them)
        profile, has_row = row_profile(np.hstack([f[0] for f in fields]), np.hstack([f[1] for f in fields]),
                                       self.s_min, self.s_max, self._flow_px(p.row_sigma_px), p.row_support)
        prior = profile if has_row else np.full(len(profile), s_fallback, np.float32)
        sides = []
        for side, (s_field, weight) in enumerate(fields):
            filled, trust, source = self._filled(greys[side], s_field, weight, prior, has_row)
            sides.append(self._resample(overlap, fb, side, filled, trust, source, s_fallback))
        combined = combine_sides(*sides, p.side_tolerance, p.min_confidence)
        return self._refined(views, overlap, combined) if p.refine_steps else combined

    def _refined(self, views: GreyViews, overlap: Overlap, depth: OverlapDepth) -> OverlapDepth:
        """The combined estimate refined photometrically along each body ray: where one of the
        `search_depths` inverse depths over the bank's range fits both cameras clearly better
        (`depth_search`) it is taken as the start, each pixel tries its neighbours' depths
        (`propagate`: an occluder's or its background's depth reaches the pixels beside the edge that
        got the other one), then `sweep_refine` moves it to its cost minimum within +-`refine_span`
        (both cameras' source images sampled at the points s0 * (1 + rel), the maps linear in rel),
        and a median filter removes the lone outliers left. The images are blurred to the flow
        grid's sampling first (no aliasing between the two views; measured at 640x320 with sigma
        0.4 / 0.65 / 0.9 / 1.6 of a grid step: indoor P90 0.40 / 0.29 / 0.26 / 0.29 px)."""
        p, ob = self.params, self.output_band(overlap)
        cameras, greys, cost = self._photometry(views, overlap)
        start = depth.inverse_depth
        maps = self._maps(cameras, ob, start)  # kept with `start`: only the pixels a step moves are projected again
        if p.search_depths:
            weight = (maps[0][2] & maps[1][2]).astype(np.float32)
            cost0 = cost(*(_sampled(g, m[0], m[1]) for g, m in zip(greys, maps)), weight)
            costs = np.stack([self._map_cost(greys, cost, (ob.search_maps[0][k], ob.search_maps[1][k]))
                              for k in range(p.search_depths)])
            searched, _ = depth_search(costs, ob.search_depths, start, cost0, p.search_gain, p.search_distinct,
                                       p.refine_min_contrast)
            start, maps = searched, self._moved(cameras, ob, maps, start, searched)
        if p.propagate_px or p.propagate_vertical_px:
            propagated = self._propagated(greys, cameras, ob, cost, start, maps)
            start, maps = propagated, self._moved(cameras, ob, maps, start, propagated)
        valid, samplers = np.ones(start.shape, bool), []
        further = self._maps(cameras, ob, start * (1 + REFINE_DELTA))
        for grey, (x0, y0, ok0), (x1, y1, ok1) in zip(greys, maps, further):
            valid &= ok0 & ok1
            samplers.append((grey, x0, y0, (x1 - x0) / REFINE_DELTA, (y1 - y0) / REFINE_DELTA))

        def sample_pair(rel: float) -> tuple[np.ndarray, np.ndarray]:
            return tuple(_sampled(grey, x0 + rel * dx, y0 + rel * dy) for grey, x0, y0, dx, dy in samplers)

        refined, _ = sweep_refine(sample_pair, start, valid, p.refine_steps, p.refine_span, cost, p.refine_min_contrast)
        if p.refine_median:
            refined = np.where(valid, cv2.medianBlur(refined, p.refine_median), refined)
        return replace(depth, inverse_depth=np.clip(refined, self.s_min, self.s_max))

    def _photometry(self, views: GreyViews, overlap: Overlap) -> tuple[tuple[int, int], list, PhotometricCost]:
        """The overlap's cameras, their images blurred to the flow grid's sampling, and the cost."""
        p, fb = self.params, self.flow_band(overlap)
        cameras = (overlap.left, overlap.right)
        greys = [views.blurred(c, REFINE_BLUR * max(fb.magnification[side], 1.0)) for side, c in enumerate(cameras)]
        cost = PhotometricCost(self._flow_px(p.refine_window_px), self._flow_px(p.refine_highpass_px),
                               round(self._flow_px(p.refine_shift_px)))
        return cameras, greys, cost

    def _propagated(self, greys: Sequence[np.ndarray], cameras: Sequence[int], ob: _OutputBand,
                    cost: PhotometricCost, start: np.ndarray, maps: list) -> np.ndarray:
        """`start` (projected as `maps`) after `propagate`, the farthest reach first; a candidate map
        is projected again only where it differs from `start` by more than PROPAGATE_CHANGE."""
        p = self.params

        def cost_at(candidate: np.ndarray) -> np.ndarray:
            changed = np.abs(candidate - start) > PROPAGATE_CHANGE * start
            return self._map_cost(greys, cost, self._moved(cameras, ob, maps, start, candidate, changed))

        shifts = []
        for r in sorted(set(p.propagate_px + p.propagate_vertical_px), reverse=True):
            k = max(1, round(self._flow_px(r)))
            shifts += [(0, k), (0, -k)] * (r in p.propagate_px) + [(k, 0), (-k, 0)] * (r in p.propagate_vertical_px)
        return propagate(cost_at, start, shifts, p.propagate_gain, p.refine_min_contrast)

    def _moved(self, cameras: Sequence[int], ob: _OutputBand, maps: list, before: np.ndarray, after: np.ndarray,
               where: np.ndarray | None = None) -> list:
        """`maps` of the inverse depths `before` as maps of `after`: the pixels `where` (default: where
        they differ) projected again."""
        where = after != before if where is None else where
        points = ob.coarse_rays[where] / after[where][:, None]
        return [_reprojected(self.rig.cameras[c], m, where, points) for c, m in zip(cameras, maps)]

    def _maps(self, cameras: Sequence[int], ob: _OutputBand, inverse_depth: np.ndarray) -> list:
        """Per camera the (x, y, valid) of the flow-grid band's body rays at per-pixel inverse depths."""
        points = ob.coarse_rays / inverse_depth[..., None]
        return [project_body_points(self.rig.cameras[c], points) for c in cameras]

    @staticmethod
    def _map_cost(greys: Sequence[np.ndarray], cost: PhotometricCost, maps) -> np.ndarray:
        """The photometric cost of every band pixel with both cameras' (x, y, valid) maps (inf where unseen)."""
        (xa, ya, va), (xb, yb, vb) = maps
        seen = va & vb
        return np.where(seen, cost(_sampled(greys[0], xa, ya), _sampled(greys[1], xb, yb), seen.astype(np.float32)),
                        np.inf)

    def upsampled(self, overlap: Overlap, depth: OverlapDepth) -> OverlapDepth:
        """A flow-grid band estimate on the output band (linear; the source nearest)."""
        up = self.output_band(overlap).upsample
        inverse, confidence = (cv2.remap(a, *up, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                               for a in (depth.inverse_depth, depth.confidence))
        source = cv2.remap(depth.source, *up, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return OverlapDepth(inverse, confidence, source, depth.fast)

    def _filled(self, grey: np.ndarray, s_field: np.ndarray, weight: np.ndarray, row_prior: np.ndarray,
                has_row: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A camera's field filtered edge-aware; where its confidence is low, the farther of the
        nearest confident pixels in the row, else the row profile `row_prior` (the fallback where
        no row has support, `has_row` False); the trust in the measurement and the source."""
        p = self.params
        radius = max(1, round(self._flow_px(p.filter_radius_px)))
        filtered, _ = weighted_guided_filter(grey.astype(np.float32) / 255.0, s_field, weight, radius, p.filter_eps)
        prior = np.broadcast_to(row_prior[:, None], s_field.shape)
        confident = weight >= p.min_confidence
        scan = occlusion_fill(np.where(confident, filtered, np.nan), round(self._flow_px(p.scan_reach_px)))
        prior = np.where(np.isnan(scan), prior, scan)
        trust = np.clip(cv2.blur(weight, (3, 3)) / p.min_confidence, 0, 1)
        filled = np.clip((trust * filtered + p.prior_weight * prior) / (trust + p.prior_weight), self.s_min, self.s_max)
        source = np.where(trust >= 0.5, MEASURED, ROW if has_row else FALLBACK)
        return filled.astype(np.float32), trust.astype(np.float32), source.astype(np.float32)

    def _fields(self, greys: list[np.ndarray], fb: _FlowBand, overlap: Overlap) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per camera of the pair (left, right): triangulated inverse depth over its flow band
        layer and its confidence, from the flow towards the other camera."""
        p = self.params
        normed = [normalized_grey(g, self._flow_px(8.0)) for g in greys]
        dis = dis_flow(p.flow_preset)
        flows = (dis.calc(normed[0], normed[1], None), dis.calc(normed[1], normed[0], None))
        centres = [self.rig.cameras[c].center_body for c in (overlap.left, overlap.right)]
        rows, cols = np.indices(flows[0].shape[:2], dtype=np.float32)
        last_col, last_row = flows[0].shape[1] - 1, flows[0].shape[0] - 1
        window = (2 * max(1, round(self._flow_px(3.0))) + 1,) * 2
        patch, reach = self._flow_px(p.border_px), self._flow_px(p.search_margin_px)
        fields = []
        for own, other in ((0, 1), (1, 0)):
            flow = flows[own]
            tx, ty = cols + flow[..., 0], rows + flow[..., 1]
            back = cv2.remap(flows[other], tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            fb_error = np.hypot(flow[..., 0] + back[..., 0], flow[..., 1] + back[..., 1])
            fb_conf = np.clip(1.0 - fb_error / self._flow_px(p.fb_tolerance_px), 0, 1)
            warped = cv2.remap(normed[other], tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            residual = cv2.boxFilter(cv2.absdiff(warped, normed[own]).astype(np.float32), cv2.CV_32F, window)
            photo_conf = np.clip(1.0 - residual / p.photo_tolerance, 0, 1)
            texture = epipolar_texture(greys[own], fb.epipolar[own], window)
            tex_conf = np.clip((texture - p.texture_min) / (p.texture_full - p.texture_min), 0, 1)
            # DIS is unreliable where its patch or the true match leaves the band: near points'
            # matches leave it on the side their flow points to
            outgoing_left = fb.near_shift * (1 if own == 0 else -1) < 0
            low, high = (reach, patch) if outgoing_left else (patch, reach)
            inside = ((tx >= patch) & (tx <= last_col - patch) & (cols >= low) & (cols <= last_col - high)
                      & (ty >= 0) & (ty <= last_row))
            seen_other = cv2.remap(fb.valid.astype(np.uint8), tx, ty, cv2.INTER_NEAREST) > 0
            rays_other = unit(cv2.remap(fb.rays[other], tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
            points, converge = triangulate(centres[own], fb.rays[own], centres[other], rays_other)
            with np.errstate(invalid='ignore', divide='ignore'):
                s = 1.0 / np.linalg.norm(points, axis=-1)
            s = np.where(converge, np.clip(s, self.s_min, self.s_max), self.s_min).astype(np.float32)
            weight = fb_conf * tex_conf * photo_conf * (fb.valid & inside & seen_other)
            fields.append((s, weight.astype(np.float32)))
        return fields

    def _resample(self, overlap: Overlap, fb: _FlowBand, side: int, s_field: np.ndarray, trust: np.ndarray,
                  source: np.ndarray, s_start: float) -> OverlapDepth:
        """A camera's field at the body ray of every output band pixel (fixed point: the point at
        the current estimate is looked up where that camera sees it)."""
        table = self.output_band(overlap).seen_at[side]
        s = np.full(table.shape, s_start, np.float32)
        for _ in range(self.params.resample_iterations):
            mapx, mapy = table.at(s)
            s = cv2.remap(s_field, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        confidence = cv2.remap(trust, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        where = cv2.remap(source, mapx, mapy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=FALLBACK)
        return OverlapDepth(np.clip(s, self.s_min, self.s_max), confidence, where.astype(np.uint8))

    def smoothed(self, new: OverlapDepth, accepted: np.ndarray | None,
                 better: np.ndarray | None = None) -> OverlapDepth:
        """Temporal blend in inverse depth against the accepted map; a scene change is taken at once,
        and so are the pixels `better` (where the new map fits the images clearly better)."""
        if accepted is None:
            return OverlapDepth(new.inverse_depth, new.confidence, new.source, fast=True)
        p = self.params
        confident = new.confidence >= p.min_confidence
        moved = np.abs(new.inverse_depth - accepted) > p.scene_change * accepted
        fast = bool(confident.any() and moved[confident].mean() > p.scene_change_fraction)
        alpha = 1.0 if fast else p.smoothing
        if better is not None and not fast:
            alpha = np.where(better, 1.0, alpha)
        blended = (accepted + alpha * (new.inverse_depth - accepted)).astype(np.float32)
        return OverlapDepth(blended, new.confidence, new.source, fast)

    def _costs(self, views: GreyViews, overlap: Overlap, *inverse_depths: np.ndarray) -> list[np.ndarray]:
        """The refinement's photometric cost of each flow-grid band map on both cameras' images."""
        (cameras, greys, cost), ob = self._photometry(views, overlap), self.output_band(overlap)
        return [self._map_cost(greys, cost, self._maps(cameras, ob, s)) for s in inverse_depths]

    def fits_better(self, views: GreyViews, overlap: Overlap, new: np.ndarray, old: np.ndarray) -> np.ndarray:
        """Where inverse depth `new` fits both cameras' images clearly better than `old` (the
        refinement's photometric cost below BETTER_FIT of the other's)."""
        new_cost, old_cost = self._costs(views, overlap, new, old)
        return new_cost < BETTER_FIT * old_cost

    # -- rig motion -------------------------------------------------------------------------------
    def transported(self, overlap: Overlap, inverse_depth: np.ndarray, rotation: np.ndarray,
                    translation: np.ndarray) -> np.ndarray:
        """A flow-grid band map of a source pose seen from another pose (X_source = rotation @ X +
        translation): per ray the fixed point where the point at the current inverse depth, seen from
        the source, takes the source map's depth along its direction (`resample_iterations`)."""
        ob, fg = self.output_band(overlap), self.flow_grid
        middle = inverse_depth.shape[1] / 2
        s = inverse_depth
        for _ in range(self.params.resample_iterations):
            seen = (ob.coarse_rays / s[..., None]) @ rotation.T + translation
            direction = unit(seen)
            pixels = fg.pixels(direction)
            column = wrapped_column_delta(pixels[..., 0], ob.coarse_columns[0] + middle, fg.width) + middle
            s_source = cv2.remap(inverse_depth, column.astype(np.float32), pixels[..., 1].astype(np.float32),
                                 cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            surface = direction / s_source[..., None] - translation
            s = (1.0 / np.linalg.norm(surface, axis=-1)).astype(np.float32)
        return np.clip(s, self.s_min, self.s_max)

    def carried(self, views: GreyViews, overlap: Overlap, inverse_depth: np.ndarray, source: Pose,
                seen: Pose, ahead: Pose | None = None) -> np.ndarray:
        """A map estimated at pose `source` moved with the rig to pose `ahead` (default `seen`) where,
        moved to `seen`, it fits the images `views` taken there no worse than unmoved (a part of the
        scene that rides with the rig, or a wrong pose, keeps its place)."""
        moved = self.transported(overlap, inverse_depth, *seen.relative_to(source))
        moved_cost, still_cost = self._costs(views, overlap, moved, inverse_depth)
        if ahead is not None:
            moved = self.transported(overlap, inverse_depth, *ahead.relative_to(source))
        return np.where(moved_cost <= still_cost, moved, inverse_depth)

    # -- composition ------------------------------------------------------------------------------
    def patch(self, overlap: Overlap, camera_index: int, inverse_depth: np.ndarray) -> BandPatch:
        """Camera `camera_index`'s band remap at the per-pixel depth, joined to its 30 m base; the
        depth on the output band (projected exactly) or on the flow-grid band (projected there and
        the maps interpolated to the output band)."""
        ob = self.output_band(overlap)
        camera = self.rig.cameras[camera_index]
        if inverse_depth.shape == ob.rays.shape[:2]:
            tx, ty, target_valid = project_body_points(camera, ob.rays / inverse_depth[..., None])
        else:
            cx, cy, coarse_valid = project_body_points(camera, ob.coarse_rays / inverse_depth[..., None])
            tx, ty = (cv2.remap(m, *ob.upsample, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for m in (cx, cy))
            # interpolated next to an invalid sample is invalid
            target_valid = cv2.remap(coarse_valid.astype(np.float32), *ob.upsample, cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE) >= 0.999
        bx, by, base_valid = ob.base[camera_index]
        beta = ob.beta
        mx, my = beta * tx + (1 - beta) * bx, beta * ty + (1 - beta) * by
        valid = np.where(beta >= 1, target_valid, target_valid & base_valid) | ((beta <= 0) & base_valid)
        mx[~valid] = -10.0
        my[~valid] = -10.0
        map1, map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        return BandPatch(ob.columns, map1, map2, valid)

    def estimate(self, images: Sequence[np.ndarray] | GreyViews, radii: dict[int, float],
                 accepted: dict[int, np.ndarray], overlaps: Iterable[int] | None = None
                 ) -> tuple[dict[int, OverlapDepth], dict[tuple[int, int], BandPatch]]:
        """Smoothed depth of the `overlaps` (indices; default all) and the composed band of both
        cameras of each; `images` are the group's images or its `GreyViews`."""
        views, wanted = grey_views(images), None if overlaps is None else set(overlaps)
        measured = {o.index: self.measure(views, o, radii.get(o.index, BASE_RADIUS_M)) for o in self.overlaps
                    if (wanted is None or o.index in wanted) and views.images[o.left] is not None
                    and views.images[o.right] is not None}
        return self.settled(measured, accepted, views)

    def settled(self, measured: dict[int, OverlapDepth], accepted: dict[int, np.ndarray], views: GreyViews | None = None
                ) -> tuple[dict[int, OverlapDepth], dict[tuple[int, int], BandPatch]]:
        """Measured overlaps smoothed against the accepted maps (with `views`, the group's images,
        taken at once where they fit clearly better), and both cameras' composed bands."""
        depths, patches = {}, {}
        for overlap in self.overlaps:
            if overlap.index not in measured:
                continue
            new, old = measured[overlap.index], accepted.get(overlap.index)
            better = None if views is None or old is None else self.fits_better(views, overlap, new.inverse_depth, old)
            depth = self.smoothed(new, old, better)
            depths[overlap.index] = depth
            for camera in (overlap.left, overlap.right):
                patches[(overlap.index, camera)] = self.patch(overlap, camera, depth.inverse_depth)
        return depths, patches


_DEPTH_ESTIMATORS: OrderedDict = OrderedDict()  # what a job process rebuilt, most recent last


def rebuilt_depth_estimator(rig: Rig, grid: ErpGrid, overlaps, depth_range, params: DepthParams) -> DepthEstimator:
    """The depth estimator of this recipe, built once per process (its geometry is cached in it)."""
    return kept(_DEPTH_ESTIMATORS, (rig.fingerprint, grid, tuple(overlaps), depth_range, params),
                lambda: DepthEstimator(rig, grid, overlaps, depth_range, params))


@dataclass(frozen=True)
class DepthJob(PortableJob):
    """Band depth of some overlaps from one group, runnable in a job process."""

    depth: DepthEstimator
    source_index: int
    images: tuple[np.ndarray, ...]
    overlaps: tuple[int, ...]
    current: dict[int, float] = field(default_factory=dict)  # accepted radius per overlap (the fallback)
    accepted: dict[int, np.ndarray] = field(default_factory=dict)  # accepted inverse depth per overlap
    pose: Pose | None = None  # the rig's pose at the source group
    accepted_poses: dict[int, Pose] = field(default_factory=dict)  # where each accepted map was estimated

    def __call__(self) -> DepthResult:
        self.depth.prepare()  # the geometry, built once (~2 s at 1280x640), is not the estimate's cost
        start = time.thread_time()
        views = GreyViews(self.images)
        depths, patches = self.depth.estimate(views, self.current, self.accepted_here(views), self.overlaps)
        return DepthResult(self.source_index, depths, patches, time.thread_time() - start, self.pose)

    def accepted_here(self, views: GreyViews) -> dict[int, np.ndarray]:
        """The accepted maps of this job's overlaps carried to its group's pose, where both poses are
        known (the temporal blend compares maps of one pose)."""
        accepted = dict(self.accepted)
        for overlap in self.depth.overlaps:
            if self.pose is not None and overlap.index in self.overlaps and overlap.index in self.accepted_poses:
                accepted[overlap.index] = self.depth.carried(views, overlap, accepted[overlap.index],
                                                             self.accepted_poses[overlap.index], self.pose)
        return accepted


@dataclass(frozen=True)
class TransportJob(PortableJob):
    """The accepted depth maps carried from their estimates' poses to the pose a later group is
    predicted to have (`ahead`), chosen per pixel on the images of this group (`seen`), composed."""

    depth: DepthEstimator
    source_index: int
    images: tuple[np.ndarray, ...]
    seen: Pose
    ahead: Pose
    estimates: dict[int, tuple[np.ndarray, Pose]]  # overlap -> accepted inverse depth and its pose
    based_on: dict[int, int]  # overlap -> the estimate's source group

    def __call__(self) -> TransportResult:
        self.depth.prepare()
        start = time.thread_time()
        views, patches = GreyViews(self.images), {}
        for overlap in self.depth.overlaps:
            if overlap.index in self.estimates:
                carried = self.depth.carried(views, overlap, *self.estimates[overlap.index], self.seen, self.ahead)
                for camera in (overlap.left, overlap.right):
                    patches[(overlap.index, camera)] = self.depth.patch(overlap, camera, carried)
        return TransportResult(self.source_index, self.based_on, patches, time.thread_time() - start)


@dataclass(frozen=True)
class DepthWarmUp(PortableJob):
    """Builds the depth estimator's geometry in the depth job process before its first estimate."""

    depth: DepthEstimator

    def __call__(self) -> None:
        self.depth.prepare()


# ------------------------------------------------------------------------------ formation
def depth_range(bank: ProjectionBank) -> tuple[float, float]:
    return min(bank.radii), max(bank.radii)


class DepthFormation(SeamFormation):
    """`ours` with per-pixel depth in every overlap band (the gated mesh is replaced by it).

    A depth job estimates the overlaps whose last estimate is at least `depth_every` groups old
    (all of them at first)."""

    def __init__(self, bank: ProjectionBank, params: FormationParams = FormationParams()) -> None:
        super().__init__(bank, params, MethodSpec('per_overlap', adaptive_seams=True))
        self.depth_params = depth_params = params.depth
        self.depth = DepthEstimator(bank.rig, bank.grid, bank.overlaps, depth_range(bank), depth_params)
        self.depths: dict[int, OverlapDepth] = {}  # accepted per overlap
        self._patches: dict[tuple[int, int], BandPatch] = {}
        self.depth_updates = {o.index: 0 for o in bank.overlaps}  # accepted depth updates per overlap
        self.fast_updates = {o.index: 0 for o in bank.overlaps}  # of which taken at once (scene change)
        self._estimated_at: dict[int, int] = {}  # overlap -> source group of its last depth job
        self.depth_poses: dict[int, Pose] = {}  # overlap -> the rig's pose where its accepted map was estimated
        self._accepted_from: dict[int, int] = {}  # overlap -> source group of its accepted map
        self.transports = {o.index: 0 for o in bank.overlaps}  # accepted maps carried to a later pose
        self._transport_lag = 1  # groups from a transport job's source to its acceptance, last seen
        self._last_pose: tuple[int, Pose] | None = None  # (index, pose) of the last group asked for a transport

    def state(self) -> dict:
        return {**super().state(), 'depth_updates': dict(self.depth_updates), 'depth_transports': dict(self.transports)}

    def warm_up_jobs(self) -> dict[str, PortableJob]:
        return {**super().warm_up_jobs(), 'depth': DepthWarmUp(self.depth)}

    def radius_job(self, group: Group) -> StateJob | None:
        """Radius candidates until every overlap has an accepted depth map (afterwards the radius
        last accepted stays the fallback of unconfident pixels, and the depth jobs get the idle CPU)."""
        return None if len(self.depths) == len(self.bank.overlaps) else super().radius_job(group)

    def depth_job(self, group: Group) -> DepthJob | None:
        last = self._estimated_at
        overlaps = tuple(o.index for o in self.bank.overlaps
                         if o.index not in last or group.index - last[o.index] >= self.depth_params.depth_every)
        if not overlaps:
            return None
        self._estimated_at.update(dict.fromkeys(overlaps, group.index))
        return DepthJob(self.depth, group.index, tuple(group.images), overlaps, self.radii,
                        {p: d.inverse_depth for p, d in self.depths.items()}, group.pose, dict(self.depth_poses))

    def transport_job(self, group: Group) -> TransportJob | None:
        """Where the rig moved since an accepted map's estimate: the maps carried to the pose
        predicted (constant velocity since the last group asked) for the group that will accept
        the result, `_transport_lag` groups on."""
        last, self._last_pose = self._last_pose, None if group.pose is None else (group.index, group.pose)
        if group.pose is None or last is None or not self.depth_poses:
            return None
        ahead = group.pose.extrapolated(last[1], self._transport_lag / max(1, group.index - last[0]))
        estimates = {p: (self.depths[p].inverse_depth, pose) for p, pose in self.depth_poses.items()}
        motions = [ahead.motion_from(pose) for pose in self.depth_poses.values()]
        if all(degrees < CARRY_MIN_DEG and metres < CARRY_MIN_M for degrees, metres in motions):
            return None
        return TransportJob(self.depth, group.index, tuple(group.images), group.pose, ahead, estimates,
                            {p: self._accepted_from[p] for p in estimates})

    def accept(self, result, group_index: int) -> None:
        if isinstance(result, TransportResult):
            self._accept_transport(result, group_index)
            return
        if not isinstance(result, DepthResult):
            super().accept(result, group_index)
            return
        with self.stage_times.stage('accept'):
            for p, depth in result.depths.items():
                self.depths[p] = depth
                self.depth_updates[p] += 1
                self.fast_updates[p] += depth.fast
                self._accepted_from[p] = result.source_index
                if result.pose is None:
                    self.depth_poses.pop(p, None)
                else:
                    self.depth_poses[p] = result.pose
            self._patches.update(result.patches)
            self._recompose({camera for _, camera in result.patches})
        self.stage_times.job('depth', result.cpu_s)

    def _accept_transport(self, result: TransportResult, group_index: int) -> None:
        """The carried bands of the overlaps whose accepted map is still the one carried."""
        self._transport_lag = max(1, group_index - result.source_index)
        current = {p for p, source in result.based_on.items() if self._accepted_from.get(p) == source}
        patches = {key: patch for key, patch in result.patches.items() if key[0] in current}
        with self.stage_times.stage('accept'):
            for p in current:
                self.transports[p] += 1
            self._patches.update(patches)
            self._recompose({camera for _, camera in patches})
        self.stage_times.job('transport', result.cpu_s)

    def _snapshot(self) -> dict:
        return {**super()._snapshot(), 'patches': dict(self._patches)}

    def _compose(self, camera: int, state: dict) -> Layer:
        """Radius bands where no depth was accepted yet, the depth bands elsewhere (a radius band a
        depth band covers is not composed)."""
        patches = {p: patch for (p, c), patch in state['patches'].items() if c == camera}
        covered = patches if self.depth_params.half_width_px >= self.params.bands.half_width_px else {}
        radii = {p: radius for p, radius in state['radii'].items() if p not in covered}
        layer = compose_layer(self.bank, camera, radii, {}, self.params.bands)
        return paste_patches(layer, patches.values())


def paste_patches(layer: Layer, patches: Iterable[BandPatch]) -> Layer:
    """`layer` with composed bands written over its columns, in place (its arrays must be the
    caller's own); weights kept, floored where valid."""
    for patch in patches:
        cols = patch.columns
        if cols[-1] - cols[0] == len(cols) - 1:  # not wrapped: a slice writes faster
            cols = slice(int(cols[0]), int(cols[-1]) + 1)
        layer.map1[:, cols], layer.map2[:, cols], layer.valid[:, cols] = patch.map1, patch.map2, patch.valid
        layer.weight[:, cols] = np.where(patch.valid, np.maximum(layer.weight[:, cols], 1e-3), 0.0)
    return layer
