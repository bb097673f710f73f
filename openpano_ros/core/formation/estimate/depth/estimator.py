"""Depth-aligned overlap bands: per-pixel depth inside every overlap band (method `depth`).

For every overlap p (cameras `left`, `right`) a state job, off the render path:
1. samples both cameras' 30 m projections over the band plus a search margin on a match grid
   (`match_width` ERP columns, by default the depth map's flow grid of `flow_width`, 640; independent
   of the output ERP), grey, locally contrast-normalized so camera gains and vignetting do not matter;
2. computes dense correspondence left -> right and right -> left (OpenCV DIS optical flow); each
   camera's pixels get a confidence: forward-backward consistency, photometric residual after the
   flow, texture along the epipolar line (an edge across it fixes the depth, one along it does
   not), and none where the patch or the true match of a near point leaves the flow band;
3. triangulates every correspondence of each camera with the rig geometry (the two camera rays
   from their own optical centres, midpoint of closest approach): inverse depth 1/|P| from the
   body origin, clamped to the depth range (the bank's nearest radius to 1 km), one field per
   camera over its 30 m layer;
4. filters each field edge-aware (confidence-weighted guided filter); an unconfident pixel takes
   the farther of the nearest confident pixels in its row (beside an occluder a camera sees the
   background its partner cannot), else the row profile: the weighted median over neighbouring
   rows of both fields, interpolated across untextured rows; the overlap's radius where no row has
   support;
5. resamples each field onto the body ray of every flow-grid band pixel through its own camera centre
   (fixed point, `resample_iterations`, through a table of where each camera sees a ray's point
   at a range of inverse depths), and combines the two: their mean where they agree, the farther
   where they disagree and it is confident (per-camera visibility at occlusions); then refines the
   result photometrically on both cameras' source images: a search over the depth range replaces
   it where another depth fits clearly better, and a +-10 % sweep along each ray finds the cost
   minimum to a fraction of a step (core.formation.estimate.depth.numerics.depth_search, sweep_refine; the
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

Longer than most modules (~420 lines): the estimator is one class whose steps share its cached
geometry (core.formation.estimate.depth.geometry); the numeric helpers are in .numerics, the jobs
in .jobs and the formation that accepts their results in core.formation.methods.depth."""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import replace

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.depth.geometry import (
    BandPatch,
    FlowBand,
    GreyViews,
    OutputBand,
    ProjectionTable,
    SeenTable,
    grey_views,
    layer_pixels,
    median_magnification,
    sampled,
)
from openpano_ros.core.formation.estimate.depth.kernels import transported_map, triangulated_inverse_depth
from openpano_ros.core.formation.estimate.depth.numerics import (
    ACCEPTED,
    FALLBACK,
    MEASURED,
    ROW,
    DepthParams,
    OverlapDepth,
    PhotometricCost,
    combine_sides,
    depth_search,
    dis_flow,
    epipolar_texture,
    membrane_fill,
    normalized_grey,
    occlusion_fill,
    project_body_points,
    propagate,
    row_profile,
    sweep_refine,
    unit,
    weighted_guided_filter,
)
from openpano_ros.core.formation.estimate.process_cache import kept
from openpano_ros.core.formation.render.overlap_bands import BandParams, band_profile
from openpano_ros.core.formation.tear_rule import image_gradient, step_pixels
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px, wrapped_column_delta
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, Overlap
from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.navigation.rig_poses import Pose

MIN_EPIPOLAR_MATCHES = 50  # confident matches the calibration check needs
REFINE_DELTA = 0.01  # relative inverse-depth step of the refinement's linear maps
REFINE_BLUR = 0.9  # Gaussian sigma (source pixels per flow-grid pixel) the refinement's images are blurred by
BETTER_FIT = 0.8  # a new map's pixels whose cost is below this share of the accepted map's are taken at once
TABLE_STEPS = 32  # a fixed-point remap table (cv2.convertMaps to CV_16SC2) holds source points to 1/32 px


def table_points(coordinates: np.ndarray) -> np.ndarray:
    """Source coordinates as a layer's fixed-point remap table holds them."""
    return np.rint(coordinates * TABLE_STEPS) / TABLE_STEPS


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
        match = min(params.match_width or params.flow_width, params.flow_width)
        self.match_grid = ErpGrid(match, max(2, round(match * grid.height / grid.width)), grid.vertical_span)
        self.match_scale = match / grid.width
        self._flow_bands: dict[int, FlowBand] = {}
        self._output_bands: dict[int, OutputBand] = {}

    def __reduce__(self):
        return rebuilt_depth_estimator, (self.rig, self.grid, self.overlaps, self.depth_range, self.params)

    # -- cached geometry --------------------------------------------------------------------------
    def _flow_px(self, pixels: float) -> float:
        return scaled_px(pixels, self.flow_grid.width)

    def _match_px(self, pixels: float) -> float:
        return scaled_px(pixels, self.match_grid.width)

    def flow_band(self, overlap: Overlap) -> FlowBand:
        if overlap.index not in self._flow_bands:
            fg = self.match_grid
            half = self._match_px(self.bands.half_width_px + self.params.search_margin_px)
            columns = band_columns(overlap.centre_column * self.match_scale, half, fg.width)
            u, v = np.meshgrid(columns, np.arange(fg.height))
            rays = fg.rays()[v, u]
            maps: list[tuple[np.ndarray, np.ndarray]] = []
            valid, own_rays = np.ones(u.shape, bool), []
            points = rays * BASE_RADIUS_M
            for camera_index in (overlap.left, overlap.right):
                camera = self.rig.cameras[camera_index]
                mapx, mapy, ok = project_body_points(camera, points)
                maps.append((mapx, mapy))
                valid &= ok
                own_rays.append(unit(points - camera.center_body).astype(np.float32))
            (map_l, map_r), (rays_l, rays_r) = maps, own_rays
            magnification = (median_magnification(*map_l, valid), median_magnification(*map_r, valid))
            pair = [self.rig.cameras[c].center_body for c in (overlap.left, overlap.right)]
            epipolar = (self._epipolar(pair[0], rays_l, pair[1]), self._epipolar(pair[1], rays_r, pair[0]))
            self._flow_bands[overlap.index] = FlowBand(int(columns[0]), (map_l, map_r), valid, (rays_l, rays_r),
                                                        self._near_shift(overlap), magnification, epipolar)
        return self._flow_bands[overlap.index]

    def _epipolar(self, centre: np.ndarray, rays: np.ndarray, other: np.ndarray) -> np.ndarray:
        """Unit match-grid direction (x, y) along which the other camera's 30 m layer shows the
        points of these rays as their distance goes from the bank's farthest to its nearest (0, 0
        where it cannot)."""
        near, far = (layer_pixels(self.match_grid, other, centre + d * rays) for d in self.depth_range)
        shift = near - far
        shift[..., 0] = wrapped_column_delta(near[..., 0], far[..., 0], self.match_grid.width)
        with np.errstate(invalid='ignore'):
            return np.nan_to_num(unit(shift)).astype(np.float32)  # none where the rays miss the sphere

    def _near_shift(self, overlap: Overlap) -> float:
        """Sign of the flow of a point at the bank's nearest radius on the overlap's centre ray."""
        mg = self.match_grid
        theta, _ = mg.angles(overlap.centre_column * self.match_scale, (mg.height - 1) / 2)
        point = self.depth_range[0] * np.array([np.sin(theta), 0.0, np.cos(theta)])
        u_left, u_right = (mg.pixels(point - self.rig.cameras[c].center_body)[0] for c in (overlap.left, overlap.right))
        return float(np.sign(wrapped_column_delta(u_right, u_left, mg.width)))

    def output_band(self, overlap: Overlap) -> OutputBand:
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
            seen_l, seen_r = (self._seen_at(overlap, camera, coarse_rays) for camera in pair)
            searched = self.params.search_depths if self.params.refine_steps else 0  # the search is the refinement's
            depths = np.linspace(self.s_min, self.s_max, searched).astype(np.float32)
            proj_l, proj_r = (ProjectionTable(self.rig.cameras[c], (self.s_min, self.s_max), coarse_rays)
                              for c in pair)
            search = (proj_l.decimated(self.params.search_step), proj_r.decimated(self.params.search_step))
            self._output_bands[overlap.index] = OutputBand(columns, beta, rays, base, coarse, coarse_rays, upsample,
                                                            (seen_l, seen_r), depths, (proj_l, proj_r), search)
        return self._output_bands[overlap.index]

    def _seen_at(self, overlap: Overlap, camera_index: int, rays: np.ndarray) -> SeenTable:
        """Where a camera sees the point at inverse depth s on each ray, tabled over s."""
        fb = self.flow_band(overlap)
        return SeenTable(self.rig.cameras[camera_index].center_body, fb.start, fb.valid.shape[1] / 2,
                         self.match_grid, (self.s_min, self.s_max), rays)

    def prepare(self) -> None:
        """Build the cached geometry of every overlap (the tables take ~2 s at 1280x640, once)."""
        for overlap in self.overlaps:
            self.output_band(overlap)

    # -- estimation -------------------------------------------------------------------------------
    def measure(self, images: Sequence[np.ndarray] | GreyViews, overlap: Overlap,
                fallback_radius: float) -> OverlapDepth:
        """The group's inverse depth on the flow-grid band of one overlap (no temporal smoothing): a
        field per camera of the pair, each resampled through its own camera centre, then combined and
        refined photometrically. `images` are the group's images or its `GreyViews`."""
        views = grey_views(images)
        fb = self.flow_band(overlap)
        greys = [cv2.remap(views.grey(c), *fb.maps[k], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                 for k, c in enumerate((overlap.left, overlap.right))]
        s_fallback = 1.0 / float(np.clip(fallback_radius, *self.depth_range))
        fields, across = self._fields(greys, fb, overlap)
        p = self.params
        if across > p.calibration_tolerance_deg * self.flow_grid.px_per_degree:
            # the matches leave the epipolar lines: the calibration is off, triangulated depth would be worse
            shape = self.output_band(overlap).coarse_rays.shape[:2]
            return OverlapDepth(np.full(shape, s_fallback, np.float32), np.zeros(shape, np.float32),
                                np.full(shape, FALLBACK, np.uint8), across_px=across, calibrated=False)
        # one row profile of both cameras' fields (their rows nearly coincide: the baseline runs along them)
        profile, has_row = row_profile(np.hstack([f[0] for f in fields]), np.hstack([f[1] for f in fields]),
                                       self.s_min, self.s_max, self._match_px(p.row_sigma_px), p.row_support)
        prior = profile if has_row else np.full(len(profile), s_fallback, np.float32)
        sides = []
        for side, (s_field, weight) in enumerate(fields):
            filled, trust, source = self._filled(greys[side], s_field, weight, prior, has_row)
            sides.append(self._resample(overlap, fb, side, filled, trust, source, s_fallback))
        left, right = sides
        combined = replace(combine_sides(left, right, p.side_tolerance, p.min_confidence), across_px=across)
        return self._refined(views, overlap, combined) if p.refine_steps else combined

    def _refined(self, views: GreyViews, overlap: Overlap, depth: OverlapDepth) -> OverlapDepth:
        """The combined estimate refined photometrically along each body ray: where one of the
        `search_depths` inverse depths over the depth range fits both cameras clearly better
        (`depth_search`) it is taken as the start, each pixel tries its neighbours' depths
        (`propagate`: an occluder's or its background's depth reaches the pixels beside the edge that
        got the other one), then `sweep_refine` moves it to its cost minimum within +-`refine_span`
        (both cameras' source images sampled at the points s0 * (1 + rel), the maps linear in rel),
        and a median filter removes the lone outliers left. The images are blurred to the flow
        grid's sampling first (no aliasing between the two views; measured at 640x320 with sigma
        0.4 / 0.65 / 0.9 / 1.6 of a grid step: indoor P90 0.40 / 0.29 / 0.26 / 0.29 px)."""
        p, ob = self.params, self.output_band(overlap)
        cameras, greys, logs, cost = self._photometry(views, overlap)
        start = depth.inverse_depth
        if p.search_depths:
            start = self._searched(logs, cost, ob, start)
        if p.propagate_px or p.propagate_vertical_px:
            start = propagate(lambda candidate: self._map_cost(logs, cost, ob.projection, candidate), start,
                              self._propagation_shifts(), p.propagate_gain, p.refine_min_contrast)
        valid, samplers = np.ones(start.shape, bool), []
        maps, further = self._maps(ob, start), self._maps(ob, start * (1 + REFINE_DELTA))
        for log, (x0, y0, ok0), (x1, y1, ok1) in zip(logs, maps, further):
            valid &= ok0 & ok1
            samplers.append((log, x0, y0, (x1 - x0) / REFINE_DELTA, (y1 - y0) / REFINE_DELTA))

        def sample_pair(rel: float) -> tuple[np.ndarray, np.ndarray]:
            left, right = (sampled(log, x0 + rel * dx, y0 + rel * dy) for log, x0, y0, dx, dy in samplers)
            return left, right

        refined, _ = sweep_refine(sample_pair, start, valid, p.refine_steps, p.refine_span, cost, p.refine_min_contrast)
        if p.refine_median:
            refined = np.where(valid, cv2.medianBlur(refined, p.refine_median), refined)
        if p.flat_filter_px:
            offset = max(float(np.linalg.norm(self.rig.cameras[c].center_body)) for c in cameras)
            refined = self._untorn(refined, sampled(greys[0], *maps[0][:2]) / 255.0, valid, offset)
        return replace(depth, inverse_depth=np.clip(refined, self.s_min, self.s_max))

    def _untorn(self, inverse_depth: np.ndarray, guide: np.ndarray, valid: np.ndarray, offset: float) -> np.ndarray:
        """The refined map where it would tear a layer, filtered edge-aware with the image it shows as
        the guide: a step between neighbouring pixels that moves a camera `offset` m from the body
        origin by more than half a flow-grid pixel, where that image has no edge (the search's
        discrete depths and the propagation leave such steps on flat walls and floors), is smoothed
        out over `flat_filter_px`; a step at an image edge (an occlusion) stays, and so does the map
        everywhere else."""
        p = self.params
        radius = max(1, round(self._flow_px(p.flat_filter_px)))
        step = np.zeros(inverse_depth.shape, np.float32)
        for axis in (0, 1):
            jump = np.abs(np.diff(inverse_depth, axis=axis, append=np.take(inverse_depth, [-1], axis=axis)))
            step = np.maximum(step, jump)
        flat = image_gradient(guide) < p.flat_gradient / 255.0
        torn = (step * offset > 0.5 * np.pi / self.flow_grid.width) & flat & valid
        if not torn.any():
            return inverse_depth
        near_tear = cv2.dilate(torn.astype(np.uint8), np.ones((2 * radius + 1,) * 2, np.uint8)) > 0
        filtered, _ = weighted_guided_filter(guide.astype(np.float32), inverse_depth, valid.astype(np.float32),
                                             radius, p.flat_filter_eps)
        return np.where(near_tear & valid, filtered, inverse_depth).astype(np.float32)

    def without_tears(self, views: GreyViews, overlap: Overlap, inverse_depth: np.ndarray) -> np.ndarray:
        """A settled or carried map smoothed where a camera's layer would tear (`_torn`), in up to
        `tear_guard` passes: filled as a membrane (`membrane_fill`) over the pixels within
        `tear_fill_px` output pixels of each tear where a camera's image is flat (textured pixels keep
        the depth they align by; a step at an occlusion the images show is no tear), from pass
        `tear_fill_textured_after` on over the textured pixels there too (a flat strip too narrow to
        spread the step between them never stops tearing), and from pass `tear_fill_wide_after` on
        within `tear_fill_wide_px` where that is wider (the bend of a steep map's crease spread over
        more pixels). The steps come from the temporal blend, the carried maps and what the untear
        filter leaves. After the first pass only the rows the last fill reached are tested (with the
        margins `_torn`'s cut rows and the next fill's flat mask need): the result is the same as
        testing every row, for 25-40 % less CPU."""
        p = self.params
        reach = max(1, round(p.tear_fill_px * self.flow_scale))
        wide = max(reach, round(self._flow_px(p.tear_fill_wide_px)))
        inverse_depth = inverse_depth.astype(np.float32)
        height = inverse_depth.shape[0]
        rows, pad = (0, height), 2 * self._stencil_rows(overlap) + wide
        for k in range(p.tear_guard):
            torn, flat = self._torn(views, overlap, inverse_depth, rows)
            if not torn.any():
                break
            side = 2 * (wide if k >= p.tear_fill_wide_after else reach) + 1
            near_tear = cv2.dilate(torn.astype(np.uint8), np.ones((side, side), np.uint8)) > 0
            inverse_depth = membrane_fill(inverse_depth, near_tear if k >= p.tear_fill_textured_after
                                          else near_tear & flat)
            # the next pass tests only the rows the filled pixels reach: elsewhere the map and so the
            # answer are those of this pass, no tear
            filled = np.flatnonzero(near_tear.any(axis=1))
            rows = (max(0, int(filled[0]) - pad), min(height, int(filled[-1]) + pad + 1))
        return inverse_depth

    def _stencil_rows(self, overlap: Overlap) -> int:
        """Flow-grid rows the tear rule's four output rows span, one more for their interpolation
        and one to spare."""
        up_y = self.output_band(overlap).upsample[1][:, 0]
        return int(np.ceil(3 * (up_y[-1] - up_y[0]) / max(1, len(up_y) - 1))) + 2

    def _torn(self, views: GreyViews, overlap: Overlap, inverse_depth: np.ndarray,
              rows: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Flow-grid band pixels next to which a camera's band patch (`patch`) would tear
        (evaluation.metrics.tears: on the output band its source point at the map's depth steps,
        beyond the base layer's step, by more than `tear_jump_px` source pixels while its image is
        flat at both), and those where either camera's image is flat. The points are the patch's
        (projected exactly, not by the projection table) as its fixed-point table holds them: the
        table's 0.02-0.04 px and the rounding turned steps the guard had passed at 0.96-0.99 px into
        tears of the layer. The steps are taken before the band's raised cosine joins the depth to
        the base: its ramp is no tear, however far the depth is from the base. With `rows` (first,
        stop) only those flow-grid rows are tested (and the flat ones found), the `_stencil_rows`
        next to a cut left out."""
        p, ob = self.params, self.output_band(overlap)
        height, width = inverse_depth.shape
        first, stop = rows or (0, height)
        up_y = ob.upsample[1][:, 0]
        out = slice(int(np.searchsorted(up_y, first, 'left')), int(np.searchsorted(up_y, stop - 1, 'right')))
        upsample = (ob.upsample[0][out], ob.upsample[1][out] - first)
        torn, flat = np.zeros(inverse_depth.shape, bool), np.zeros(inverse_depth.shape, bool)
        for camera in (overlap.left, overlap.right):
            x, y, valid = project_body_points(self.rig.cameras[camera],
                                              ob.coarse_rays[first:stop] / inverse_depth[first:stop, :, None])
            flat[first:stop] |= self._flat(views, camera, x, y)
            tx, ty, seen = self._upsampled(upsample, x, y, valid)
            bx, by = (m[out] for m in ob.base[camera][:2])
            tears = step_pixels(table_points(tx) - table_points(bx), table_points(ty) - table_points(by),
                                seen & (ob.beta > 0) & self._flat(views, camera, tx, ty), p.tear_jump_px, True)
            columns, coarse_rows = (np.clip(np.rint(m[tears]).astype(int), 0, n - 1)
                                    for m, n in zip(upsample, (width, stop - first)))
            torn[coarse_rows + first, columns] = True
        edge = self._stencil_rows(overlap)  # where the rows are cut, the rule sees only part of its steps
        if first > 0:
            torn[first:first + edge] = False
        if stop < height:
            torn[stop - edge:stop] = False
        return torn, flat

    @staticmethod
    def _upsampled(upsample: tuple[np.ndarray, np.ndarray], x: np.ndarray, y: np.ndarray, valid: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flow-grid band maps (x, y, valid) interpolated at the output band's `upsample` coordinates
        (interpolated next to an invalid sample is invalid)."""
        tx, ty = (cv2.remap(m, *upsample, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for m in (x, y))
        seen = cv2.remap(valid.astype(np.float32), *upsample, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE) >= 0.999
        return tx, ty, seen

    def _flat(self, views: GreyViews, camera: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Where the camera's image gradient at source points (x, y) is below `tear_edge_grey`."""
        gradient = cv2.remap(views.gradient(camera), x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return gradient < self.params.tear_edge_grey

    def _photometry(self, views: GreyViews, overlap: Overlap) -> tuple[tuple[int, int], list, list, PhotometricCost]:
        """The overlap's cameras, their images blurred to the flow grid's sampling and the logs of
        those, and the cost (of log samples)."""
        p, fb = self.params, self.flow_band(overlap)
        cameras = (overlap.left, overlap.right)
        per_px = self.match_grid.width / self.flow_grid.width  # the magnification is per match-grid px
        sigmas = [REFINE_BLUR * max(fb.magnification[side] * per_px, 1.0) for side in (0, 1)]
        greys = [views.blurred(c, sigma) for c, sigma in zip(cameras, sigmas)]
        logs = [views.blurred_log(c, sigma) for c, sigma in zip(cameras, sigmas)]
        cost = PhotometricCost(self._flow_px(p.refine_window_px), self._flow_px(p.refine_highpass_px),
                               round(self._flow_px(p.refine_shift_px)), logged=True)
        return cameras, greys, logs, cost

    def _searched(self, logs: Sequence[np.ndarray], cost: PhotometricCost, ob: OutputBand,
                  start: np.ndarray) -> np.ndarray:
        """`start` where `depth_search` takes one of the search depths, searched on every
        `search_step`-th row and column (the cost's lengths scaled with it) and taken there by the
        step x step block of pixels: coarse to fine, the propagation and the sweep that follow
        work at the full resolution."""
        p, step, tables = self.params, self.params.search_step, ob.search_projection
        coarse = replace(cost, window=cost.window / step, highpass=cost.highpass / step,
                         shift=max(1, round(cost.shift / step)) if cost.shift else 0)
        sub = np.ascontiguousarray(start[::step, ::step])
        cost0 = coarse.of_difference(*tables[0].difference(logs[0], tables[1], logs[1], sub))
        costs = np.stack([self._map_cost(logs, coarse, tables, np.full(sub.shape, d, np.float32))
                          for d in ob.search_depths])
        searched, taken = depth_search(costs, ob.search_depths, sub, cost0, p.search_gain, p.search_distinct,
                                       p.refine_min_contrast)
        if step == 1:
            return searched
        height, width = start.shape
        block = np.ones((step, step), np.uint8)
        taken, searched = (np.kron(a, block)[:height, :width] for a in (taken.astype(np.uint8), searched))
        return np.where(taken > 0, searched, start).astype(np.float32)

    def _propagation_shifts(self) -> list[tuple[int, int]]:
        """The (dy, dx) of `propagate`'s candidates on the flow grid, the farthest reach first."""
        p, shifts = self.params, []
        for r in sorted(set(p.propagate_px + p.propagate_vertical_px), reverse=True):
            k = max(1, round(self._flow_px(r)))
            shifts += [(0, k), (0, -k)] * (r in p.propagate_px) + [(k, 0), (-k, 0)] * (r in p.propagate_vertical_px)
        return shifts

    @staticmethod
    def _maps(ob: OutputBand, inverse_depth: np.ndarray) -> list:
        """Per camera of the pair the (x, y, valid) of the flow-grid band's body rays at per-pixel
        inverse depths (from the projection tables)."""
        return [table.at(inverse_depth) for table in ob.projection]

    @staticmethod
    def _map_cost(logs: Sequence[np.ndarray], cost: PhotometricCost, tables: Sequence[ProjectionTable],
                  inverse_depth: np.ndarray) -> np.ndarray:
        """The photometric cost of every band pixel of both cameras' projection `tables` at per-pixel
        inverse depths (inf where unseen)."""
        difference, weight = tables[0].difference(logs[0], tables[1], logs[1], inverse_depth)
        return np.where(weight > 0, cost.of_difference(difference, weight), np.inf)

    def upsampled(self, overlap: Overlap, depth: OverlapDepth) -> OverlapDepth:
        """A flow-grid band estimate on the output band (linear; the source nearest)."""
        up = self.output_band(overlap).upsample
        inverse, confidence = (cv2.remap(a, *up, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                               for a in (depth.inverse_depth, depth.confidence))
        source = cv2.remap(depth.source, *up, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return replace(depth, inverse_depth=inverse, confidence=confidence, source=source)

    def _filled(self, grey: np.ndarray, s_field: np.ndarray, weight: np.ndarray, row_prior: np.ndarray,
                has_row: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A camera's field filtered edge-aware; where its confidence is low, the farther of the
        nearest confident pixels in the row, else the row profile `row_prior` (the fallback where
        no row has support, `has_row` False); the trust in the measurement and the source."""
        p = self.params
        radius = max(1, round(self._match_px(p.filter_radius_px)))
        filtered, _ = weighted_guided_filter(grey.astype(np.float32) / 255.0, s_field, weight, radius, p.filter_eps)
        prior = np.broadcast_to(row_prior[:, None], s_field.shape)
        confident = weight >= p.min_confidence
        scan = occlusion_fill(np.where(confident, filtered, np.nan), round(self._match_px(p.scan_reach_px)))
        prior = np.where(np.isnan(scan), prior, scan)
        trust = np.clip(cv2.blur(weight, (3, 3)) / p.min_confidence, 0, 1)
        filled = np.clip((trust * filtered + p.prior_weight * prior) / (trust + p.prior_weight), self.s_min, self.s_max)
        source = np.where(trust >= 0.5, MEASURED, ROW if has_row else FALLBACK)
        return filled.astype(np.float32), trust.astype(np.float32), source.astype(np.float32)

    def _fields(self, greys: list[np.ndarray], fb: FlowBand, overlap: Overlap
                ) -> tuple[list[tuple[np.ndarray, np.ndarray]], float]:
        """Per camera of the pair (left, right): triangulated inverse depth over its flow band
        layer and its confidence, from the flow towards the other camera; and the median distance
        (flow-grid px) of the confident matches from their epipolar lines (0 with too few)."""
        p = self.params
        normed = [normalized_grey(g, self._match_px(8.0)) for g in greys]
        dis = dis_flow(p.flow_preset)
        # cv2's stubs make calc's flow argument required; None (OpenCV allocates it) is the documented call
        flows = (dis.calc(normed[0], normed[1], None),  # pyright: ignore[reportCallIssue, reportArgumentType]
                 dis.calc(normed[1], normed[0], None))  # pyright: ignore[reportCallIssue, reportArgumentType]
        centres = [self.rig.cameras[c].center_body for c in (overlap.left, overlap.right)]
        rows, cols = np.indices(flows[0].shape[:2], dtype=np.float32)
        last_col, last_row = flows[0].shape[1] - 1, flows[0].shape[0] - 1
        side = 2 * max(1, round(self._match_px(3.0))) + 1
        window = (side, side)
        patch, reach = self._match_px(p.border_px), self._match_px(p.search_margin_px)
        fields, across = [], []
        for own, other in ((0, 1), (1, 0)):
            flow = flows[own]
            tx, ty = cols + flow[..., 0], rows + flow[..., 1]
            back = cv2.remap(flows[other], tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            fb_error = np.hypot(flow[..., 0] + back[..., 0], flow[..., 1] + back[..., 1])
            fb_conf = np.clip(1.0 - fb_error / self._match_px(p.fb_tolerance_px), 0, 1)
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
            rays_other = cv2.remap(fb.rays[other], tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            s = triangulated_inverse_depth(centres[own], fb.rays[own], centres[other], rays_other, self.s_min,
                                           self.s_max)
            weight = fb_conf * tex_conf * photo_conf * (fb.valid & inside & seen_other)
            fields.append((s, weight.astype(np.float32)))
            direction = fb.epipolar[own]
            across.append(np.abs(flow[..., 1] * direction[..., 0] - flow[..., 0] * direction[..., 1])[weight > 0.5])
        confident = np.concatenate(across)
        return fields, float(np.median(confident)) if confident.size >= MIN_EPIPOLAR_MATCHES else 0.0

    def _resample(self, overlap: Overlap, fb: FlowBand, side: int, s_field: np.ndarray, trust: np.ndarray,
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
            return replace(new, fast=True)
        p = self.params
        confident = new.confidence >= p.min_confidence
        moved = np.abs(new.inverse_depth - accepted) > p.scene_change * accepted
        fast = bool(confident.any() and moved[confident].mean() > p.scene_change_fraction)
        alpha = 1.0 if fast else p.smoothing
        if better is not None and not fast:
            alpha = np.where(better, 1.0, alpha)
        blended = (accepted + alpha * (new.inverse_depth - accepted)).astype(np.float32)
        return replace(new, inverse_depth=blended, fast=fast)

    def _costs(self, views: GreyViews, overlap: Overlap, *inverse_depths: np.ndarray) -> list[np.ndarray]:
        """The refinement's photometric cost of each flow-grid band map on both cameras' images."""
        (_, _, logs, cost), ob = self._photometry(views, overlap), self.output_band(overlap)
        return [self._map_cost(logs, cost, ob.projection, s) for s in inverse_depths]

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
        rotation, translation = (np.ascontiguousarray(a, np.float64) for a in (rotation, translation))
        moved = transported_map(ob.coarse_rays, np.ascontiguousarray(inverse_depth, np.float32), rotation, translation,
                                float(ob.coarse_columns[0]), fg.width, fg.height, fg.vertical_span,
                                self.params.resample_iterations)
        return np.clip(moved, self.s_min, self.s_max)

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
            coarse = project_body_points(camera, ob.coarse_rays / inverse_depth[..., None])
            tx, ty, target_valid = self._upsampled(ob.upsample, *coarse)
        bx, by, base_valid = ob.base[camera_index]
        beta = ob.beta
        mx, my = beta * tx + (1 - beta) * bx, beta * ty + (1 - beta) * by
        valid = np.where(beta >= 1, target_valid, target_valid & base_valid) | ((beta <= 0) & base_valid)
        mx[~valid] = -10.0
        my[~valid] = -10.0
        map1, map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        return BandPatch(ob.columns, map1, map2, valid)

    def estimate(self, images: Sequence[np.ndarray] | GreyViews, radii: dict[int, float],
                 accepted: dict[int, np.ndarray], overlaps: Iterable[int] | None = None,
                 refined: Iterable[int] = ()) -> tuple[dict[int, OverlapDepth], dict[tuple[int, int], BandPatch]]:
        """Smoothed depth of the `overlaps` (indices; default all) and the composed band of both
        cameras of each; `images` are the group's images or its `GreyViews`. The `refined` overlaps
        that have an accepted map start from it (`refined_from`) instead of a measurement."""
        views, wanted, warm = grey_views(images), None if overlaps is None else set(overlaps), set(refined)
        measured = {o.index: self.refined_from(views, o, accepted[o.index]) if o.index in warm and o.index in accepted
                    else self.measure(views, o, radii.get(o.index, BASE_RADIUS_M)) for o in self.overlaps
                    if (wanted is None or o.index in wanted) and views.images[o.left] is not None
                    and views.images[o.right] is not None}
        return self.settled(measured, accepted, views)

    def refined_from(self, views: GreyViews, overlap: Overlap, inverse_depth: np.ndarray) -> OverlapDepth:
        """The photometric refinement (`_refined`: search, propagation, sweep) started from a map
        instead of a measurement: about half an estimate's CPU (no DIS flow, no triangulated fields).
        Started from the accepted map of a rig that moved little since (`DepthFormation`), it is as
        accurate as a measurement on the synthetic scenes."""
        shape = inverse_depth.shape
        start = OverlapDepth(inverse_depth.astype(np.float32), np.ones(shape, np.float32),
                             np.full(shape, ACCEPTED, np.uint8))
        return self._refined(views, overlap, start) if self.params.refine_steps else start

    def settled(self, measured: dict[int, OverlapDepth], accepted: dict[int, np.ndarray], views: GreyViews | None = None
                ) -> tuple[dict[int, OverlapDepth], dict[tuple[int, int], BandPatch]]:
        """Measured overlaps smoothed against the accepted maps (with `views`, the group's images,
        taken at once where they fit clearly better), and both cameras' composed bands; an overlap
        whose calibration check failed (`calibrated` False) is passed on as measured, without bands."""
        depths, patches = {}, {}
        for overlap in self.overlaps:
            if overlap.index not in measured:
                continue
            new, old = measured[overlap.index], accepted.get(overlap.index)
            if not new.calibrated:
                depths[overlap.index] = new
                continue
            better = None if views is None or old is None else self.fits_better(views, overlap, new.inverse_depth, old)
            depth = self.smoothed(new, old, better)
            if views is not None and self.params.tear_guard:
                depth = replace(depth, inverse_depth=self.without_tears(views, overlap, depth.inverse_depth))
            depths[overlap.index] = depth
            for camera in (overlap.left, overlap.right):
                patches[(overlap.index, camera)] = self.patch(overlap, camera, depth.inverse_depth)
        return depths, patches


_DEPTH_ESTIMATORS: OrderedDict = OrderedDict()  # what a job process rebuilt, most recent last


def rebuilt_depth_estimator(rig: Rig, grid: ErpGrid, overlaps, depth_range, params: DepthParams) -> DepthEstimator:
    """The depth estimator of this recipe, built once per process (its geometry is cached in it)."""
    return kept(_DEPTH_ESTIMATORS, (rig.fingerprint, grid, tuple(overlaps), depth_range, params),
                lambda: DepthEstimator(rig, grid, overlaps, depth_range, params))
