"""Per-overlap radius selection from bidirectional SIFT matches, with a photometric fallback.

Paper Sec. IV-A (eqs. erp-ray, ray-sphere, radius-score). For every adjacent-camera overlap p
(cameras `left`, `right` of `ProjectionBank.overlaps`):

1. Mutual-nearest-neighbour SIFT matches (BFMatcher cross-check plus an optional Lowe ratio on
   the forward direction) between the two *raw* images, restricted to the image regions that see
   the overlap: pixels whose ERP position at the 30 m layer lies within +-`band_px` columns of
   the overlap centre column and that both cameras see there. These masks are computed once
   per rig and cached (`overlap_image_masks`).
2. Matched keypoints are lifted to rays with the camera model (delivered pixel (u, v) of an
   `upside_down` camera is calibrated pixel (W-1-u, H-1-v)), rotated into the body frame B.
3. For every radius r of the bank, each ray is intersected with the sphere |x| = r centred at
   the origin of B from its camera centre c_i:
       x = c_i + tau d,  tau = -c_i.d + sqrt((c_i.d)^2 + r^2 - |c_i|^2)
   and both points are projected into the ERP (`ErpGrid.pixels`). e_{p,n}(r) is the Euclidean
   ERP displacement with horizontal wrap. A match whose smallest displacement over all radii
   exceeds `outlier_px` "fits no layer" and is rejected before scoring.
4. S_p(r) = 65th percentile of the remaining displacements; r_hat = argmin_r S_p(r). A candidate
   needs >= `min_matches` valid matches and an improvement S_p(r_current) - S_p(r_hat) >=
   `min_improvement_px`; otherwise the candidate keeps the current radius.
5. With fewer than `min_matches` valid matches, the photometric fallback scores each radius by
   the median of a per-pixel seam cost over the band around the centre column where both
   r-layers are valid (`cost_fn`, default: mean absolute RGB difference / 255, the D_c term of
   eq. seam-image-cost). Its candidate must be lower by `min_photometric_improvement` (cost
   units) than the current radius; temporal acceptance always needs two confirmations there
   (see `temporal_policy`).

Units: every pixel threshold in `RadiusParams` is given in pixels of the paper's 1280-wide ERP
(`reference_width`) and scaled by grid.width / reference_width. Scores and improvements in a
`RadiusCandidate` are in pixels of the selector's ERP grid (photometric: cost units).

Longer than most modules (~480 lines): feature regions, matching, ray-sphere scoring and the
photometric fallback form one estimator of the paper.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import (
    REFERENCE_WIDTH,
    ErpGrid,
    band_columns,
    wrapped_column_delta,
    wrapped_pixel_distance,
)
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, Overlap, ProjectionBank
from openpano_ros.core.geometry.rig import Camera, Rig

Source = Literal['features', 'photometric', 'none']
CostFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class RadiusParams:
    """Radius-selection settings; pixel values are at `reference_width` ERP columns."""

    percentile: float = 0.65
    min_matches: int = 8
    min_improvement_px: float = 0.18
    accelerate_px: float = 0.5  # carried to candidates for the 'ours' temporal policy
    max_features: int = 1500  # per camera and overlap region
    outlier_px: float = 12.0  # a match whose best layer displacement exceeds this fits no layer
    band_px: float = 72.0  # feature-mask half-width around the overlap centre: where the radius is applied
    lowe_ratio: float | None = 0.9  # forward-direction ratio test on top of the cross-check
    photometric_band_px: float = 72.0  # half-width of the photometric scoring band
    min_photometric_improvement: float = 0.001  # in cost units (mean abs RGB diff / 255)
    min_photometric_pixels: int = 200  # valid pixels of both layers needed to score a radius
    mask_step: int = 4  # image subsampling when building the overlap masks
    detect_scale: float = 0.5  # SIFT on the overlap region resampled by this factor (1.0: ~4x the CPU)
    workers: int = 1  # threads for per-region SIFT (OpenCV already parallelizes SIFT internally)
    reference_width: int = REFERENCE_WIDTH

    def __post_init__(self) -> None:
        if not 0.0 < self.percentile < 1.0:
            raise ValueError(f'percentile must be in (0, 1), got {self.percentile}')
        if self.min_matches < 1:
            raise ValueError(f'min_matches must be >= 1, got {self.min_matches}')
        if not 0.0 < self.detect_scale <= 1.0:
            raise ValueError(f'detect_scale must be in (0, 1], got {self.detect_scale}')
        if self.max_features < 1:
            raise ValueError(f'max_features must be >= 1, got {self.max_features}')
        if self.lowe_ratio is not None and not 0.0 < self.lowe_ratio <= 1.0:
            raise ValueError(f'lowe_ratio must be in (0, 1] or None, got {self.lowe_ratio}')


@dataclass(frozen=True, eq=False)
class MatchSet:
    """Matches of one overlap: image pixels (delivered), body rays and ERP positions per radius."""

    uv_left: np.ndarray  # (N, 2) delivered image pixels of the left camera
    uv_right: np.ndarray  # (N, 2)
    rays_left: np.ndarray  # (N, 3) unit rays in B
    rays_right: np.ndarray  # (N, 3)
    radii: tuple[float, ...]
    erp_left: np.ndarray  # (N, R, 2) ERP positions of the sphere intersections
    erp_right: np.ndarray  # (N, R, 2)
    displacement: np.ndarray  # (N, R) wrapped ERP distance, NaN where no intersection
    inliers: np.ndarray  # (N,) bool: fits at least one layer

    def __len__(self) -> int:
        return len(self.uv_left)

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    def controls(self, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Inlier ERP positions (left, right) at `radius` (must be one of `radii`)."""
        k = self.radii.index(float(radius))
        ok = self.inliers & np.isfinite(self.displacement[:, k])
        return self.erp_left[ok, k], self.erp_right[ok, k]


@dataclass(frozen=True, eq=False)
class RadiusCandidate:
    """Result of one estimation for one overlap.

    `radius` is the proposed radius: the argmin `best` when the candidate is valid and improves
    on `current` by the required margin, otherwise `current` ("keep current"). `improvement` is
    S(current) - S(best) (ERP pixels for 'features', cost units for 'photometric', 0 for
    'none'); `accelerate_px` is the 'ours' acceleration threshold in the same pixels.
    """

    overlap: int
    radius: float
    scores: dict[float, float] | None
    n_matches: int
    source: Source
    improvement: float
    current: float = BASE_RADIUS_M
    best: float | None = None
    accelerate_px: float = 0.5
    source_group: int | None = None
    matches: MatchSet | None = field(default=None, repr=False)

    @property
    def keeps_current(self) -> bool:
        return self.radius == self.current


def sphere_intersection(centre: np.ndarray, rays: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Points where rays (N, 3) from `centre` hit the sphere |x| = radius; validity (N,)."""
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    rays = np.asarray(rays, dtype=np.float64)
    b = rays @ centre
    disc = b * b + radius * radius - centre @ centre
    with np.errstate(invalid='ignore'):
        tau = -b + np.sqrt(disc)
    valid = (disc >= 0) & (tau > 0)
    return centre + tau[..., None] * rays, valid


def displacement_table(rays_left: np.ndarray, centre_left: np.ndarray, rays_right: np.ndarray,
                       centre_right: np.ndarray, grid: ErpGrid, radii) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ERP displacements e_n(r) (N, R) (NaN = no intersection) and positions (N, R, 2) left/right."""
    radii = [float(r) for r in radii]
    n = len(rays_left)
    disp = np.full((n, len(radii)), np.nan)
    pos_l = np.full((n, len(radii), 2), np.nan)
    pos_r = np.full((n, len(radii), 2), np.nan)
    for k, radius in enumerate(radii):
        xl, vl = sphere_intersection(centre_left, rays_left, radius)
        xr, vr = sphere_intersection(centre_right, rays_right, radius)
        pl, pr = grid.pixels(xl), grid.pixels(xr)
        ok = vl & vr
        pos_l[ok, k], pos_r[ok, k] = pl[ok], pr[ok]
        disp[ok, k] = wrapped_pixel_distance(pl[ok], pr[ok], grid.width)
    return disp, pos_l, pos_r


def _fits_some_layer(disp: np.ndarray, outlier_px: float | None) -> np.ndarray:
    finite = np.asarray(np.isfinite(disp).any(axis=1))
    if outlier_px is None:
        return finite
    best = np.where(np.isfinite(disp), disp, np.inf).min(axis=1)
    return finite & (best <= outlier_px)


def _scores_from_table(disp: np.ndarray, keep: np.ndarray, radii, percentile: float):
    scores, counts = {}, {}
    for k, radius in enumerate(radii):
        values = disp[keep, k]
        values = values[np.isfinite(values)]
        counts[float(radius)] = int(values.size)
        scores[float(radius)] = float(np.quantile(values, percentile)) if values.size else math.nan
    return scores, counts


def radius_scores(rays_left: np.ndarray, centre_left: np.ndarray, rays_right: np.ndarray,
                  centre_right: np.ndarray, grid: ErpGrid, radii, percentile: float = 0.65,
                  outlier_px: float | None = None) -> tuple[dict[float, float], dict[float, int]]:
    """S(r) (percentile of valid ERP displacements, NaN without any) and valid counts per radius.

    With `outlier_px` (grid pixels), matches whose smallest displacement over `radii` exceeds it
    are rejected first ("fit no layer").
    """
    disp, _, _ = displacement_table(rays_left, centre_left, rays_right, centre_right, grid, radii)
    return _scores_from_table(disp, _fits_some_layer(disp, outlier_px), radii, percentile)


def mean_abs_rgb_cost(band_a: np.ndarray, band_b: np.ndarray, valid_both: np.ndarray) -> np.ndarray:
    """Default photometric cost: mean absolute RGB difference / 255 (H, Wb), 0 where invalid."""
    diff = np.abs(band_a.astype(np.float32) - band_b.astype(np.float32))
    if diff.ndim == 3:
        diff = diff.mean(axis=2)
    cost = diff / 255.0
    cost[~valid_both] = 0.0
    return cost


def _camera_rays_body(camera: Camera, uv_delivered: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame unit rays (N, 3) and validity of delivered image pixels (N, 2)."""
    uv = np.asarray(uv_delivered, dtype=np.float64)
    if camera.upside_down:
        uv = np.stack([camera.width - 1 - uv[..., 0], camera.height - 1 - uv[..., 1]], axis=-1)
    rays, valid = camera.model.unproject(uv)
    valid &= camera.model.in_image(uv)
    if camera.mask is not None:
        iu = np.clip(np.rint(uv[..., 0]).astype(int), 0, camera.width - 1)
        iv = np.clip(np.rint(uv[..., 1]).astype(int), 0, camera.height - 1)
        valid &= camera.mask[iv, iu]
    return rays @ camera.T_cam_body[:3, :3], valid


def overlap_image_masks(rig: Rig, bank: ProjectionBank, overlap: Overlap, band_px: float,
                        step: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Delivered-image masks (H, W) bool of the left and right camera that see the overlap.

    A pixel qualifies when its ray hits the 30 m sphere at an ERP position within +-band_px
    columns (grid pixels) of the overlap centre, and the other camera is valid there.
    """
    grid = bank.grid
    masks = []
    for this, other in ((overlap.left, overlap.right), (overlap.right, overlap.left)):
        camera = rig.cameras[this]
        # sample the centres of step x step blocks in calibrated pixels; flip the mask at the end
        us = np.arange(camera.width // step + 1) * step + (step - 1) / 2
        vs = np.arange(camera.height // step + 1) * step + (step - 1) / 2
        uv = np.stack(np.meshgrid(us, vs), axis=-1)
        rays_cam, valid = camera.model.unproject(uv)
        valid &= camera.model.in_image(uv)
        rays = rays_cam @ camera.T_cam_body[:3, :3]
        points, hit = sphere_intersection(camera.center_body, rays.reshape(-1, 3), BASE_RADIUS_M)
        erp = grid.pixels(points).reshape(uv.shape)
        valid &= hit.reshape(valid.shape)
        valid &= np.abs(wrapped_column_delta(erp[..., 0], overlap.centre_column, grid.width)) <= band_px
        iu = np.mod(np.rint(erp[..., 0]).astype(int), grid.width)
        iv = np.clip(np.rint(erp[..., 1]).astype(int), 0, grid.height - 1)
        valid &= bank.base(other).valid[iv, iu] & bank.base(this).valid[iv, iu]
        mask = np.repeat(np.repeat(valid, step, axis=0), step, axis=1)[:camera.height, :camera.width]
        if camera.mask is not None:
            mask &= camera.mask
        if camera.upside_down:
            mask = mask[::-1, ::-1]
        masks.append(np.ascontiguousarray(mask))
    return masks[0], masks[1]


def gray(image: np.ndarray) -> np.ndarray:
    """uint8 grey of a core image (RGB or already mono)."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def detect_region(image: np.ndarray, mask: np.ndarray, max_features: int, scale: float = 1.0):
    """SIFT keypoint positions (N, 2) and descriptors inside `mask`, on the mask's bounding box.

    With `scale` < 1 the crop is resampled first (INTER_AREA); positions are returned in the
    pixels of `image`.
    """
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return np.zeros((0, 2)), None
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    crop = np.ascontiguousarray(gray(image[r0:r1, c0:c1]))
    crop_mask = mask[r0:r1, c0:c1].astype(np.uint8) * 255
    if scale != 1.0:
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
        crop_mask = cv2.resize(crop_mask, size, interpolation=cv2.INTER_NEAREST)
    sift = cv2.SIFT.create(nfeatures=max_features)
    keypoints, descriptors = sift.detectAndCompute(crop, crop_mask)
    if descriptors is None or not keypoints:
        return np.zeros((0, 2)), None
    uv = np.array([kp.pt for kp in keypoints], dtype=np.float64)
    if scale != 1.0:
        uv = (uv + 0.5) * np.array([(c1 - c0) / crop.shape[1], (r1 - r0) / crop.shape[0]]) - 0.5
    return uv + (c0, r0), descriptors


def mutual_matches(desc_a: np.ndarray | None, desc_b: np.ndarray | None,
                   lowe_ratio: float | None = None) -> np.ndarray:
    """Index pairs (M, 2) of mutual nearest neighbours (L2), optionally passing a ratio test a->b.

    Equivalent to BFMatcher(NORM_L2, crossCheck=True) (plus the ratio test), computed from one
    squared-distance matrix, which is faster than the two matcher passes.
    """
    if desc_a is None or desc_b is None or len(desc_a) == 0 or len(desc_b) == 0:
        return np.zeros((0, 2), dtype=int)
    a = np.asarray(desc_a, dtype=np.float32)
    b = np.asarray(desc_b, dtype=np.float32)
    dist = (a * a).sum(axis=1)[:, None] + (b * b).sum(axis=1)[None, :] - 2.0 * (a @ b.T)
    forward = dist.argmin(axis=1)
    backward = dist.argmin(axis=0)
    index = np.arange(len(a))
    keep = backward[forward] == index
    if lowe_ratio is not None and len(b) >= 2:
        two = np.partition(dist, 1, axis=1)[:, :2]
        best, second = np.maximum(two[:, 0], 0.0), np.maximum(two[:, 1], 0.0)
        keep &= best <= (lowe_ratio ** 2) * second
    return np.stack([index[keep], forward[keep]], axis=1)


class RadiusSelector:
    """Estimates per-overlap radius candidates from one four-view group (worker-thread job)."""

    def __init__(self, rig: Rig, bank: ProjectionBank, params: RadiusParams = RadiusParams(),
                 cost_fn: CostFn | None = None) -> None:
        self.rig, self.bank, self.params = rig, bank, params
        self.grid = bank.grid
        self.radii = tuple(float(r) for r in bank.radii)
        self.px_scale = self.grid.width / params.reference_width
        self.cost_fn = cost_fn or mean_abs_rgb_cost
        self._masks: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    # -- cached geometry ------------------------------------------------------------------------
    def masks(self, overlap: Overlap) -> tuple[np.ndarray, np.ndarray]:
        if overlap.index not in self._masks:
            self._masks[overlap.index] = overlap_image_masks(
                self.rig, self.bank, overlap, self.params.band_px * self.px_scale, self.params.mask_step)
        return self._masks[overlap.index]

    def prepare(self) -> None:
        """Build every overlap mask now (otherwise on first use)."""
        for overlap in self.bank.overlaps:
            self.masks(overlap)

    # -- estimation -----------------------------------------------------------------------------
    def estimate(self, images: list[np.ndarray], current: dict[int, float] | None = None,
                 source_group: int | None = None) -> dict[int, RadiusCandidate]:
        """Candidates for every overlap; `current` maps overlap index -> accepted radius (30 m)."""
        if len(images) != len(self.rig):
            raise ValueError(f'expected {len(self.rig)} images, got {len(images)}')
        for camera, image in zip(self.rig.cameras, images):
            if image is not None:
                camera.check_image_shape(image.shape)
        current = current or {}
        self.prepare()
        jobs = []
        for overlap in self.bank.overlaps:
            mask_l, mask_r = self._masks[overlap.index]
            jobs.append((overlap.left, mask_l))
            jobs.append((overlap.right, mask_r))

        def detect(job):
            cam, mask = job
            if images[cam] is None:
                return np.zeros((0, 2)), None
            return detect_region(images[cam], mask, self.params.max_features, self.params.detect_scale)

        if self.params.workers > 1:
            with ThreadPoolExecutor(self.params.workers) as pool:
                features = list(pool.map(detect, jobs))
        else:
            features = [detect(job) for job in jobs]

        result = {}
        for k, overlap in enumerate(self.bank.overlaps):
            (uv_l, des_l), (uv_r, des_r) = features[2 * k], features[2 * k + 1]
            pairs = mutual_matches(des_l, des_r, self.params.lowe_ratio)
            matches = self.match_set(overlap, uv_l[pairs[:, 0]], uv_r[pairs[:, 1]])
            cur = float(current.get(overlap.index, BASE_RADIUS_M))
            result[overlap.index] = self.candidate_from_matches(overlap, matches, cur, images, source_group)
        return result

    def match_set(self, overlap: Overlap, uv_left: np.ndarray, uv_right: np.ndarray) -> MatchSet:
        """Lift matched delivered pixels of an overlap to rays, ERP positions and inlier flags."""
        cam_l, cam_r = self.rig.cameras[overlap.left], self.rig.cameras[overlap.right]
        rays_l, ok_l = _camera_rays_body(cam_l, uv_left.reshape(-1, 2))
        rays_r, ok_r = _camera_rays_body(cam_r, uv_right.reshape(-1, 2))
        ok = ok_l & ok_r
        uv_left, uv_right, rays_l, rays_r = uv_left[ok], uv_right[ok], rays_l[ok], rays_r[ok]
        disp, pos_l, pos_r = displacement_table(rays_l, cam_l.center_body, rays_r, cam_r.center_body,
                                                self.grid, self.radii)
        inliers = _fits_some_layer(disp, self.params.outlier_px * self.px_scale)
        return MatchSet(uv_left, uv_right, rays_l, rays_r, self.radii, pos_l, pos_r, disp, inliers)

    def candidate_from_matches(self, overlap: Overlap, matches: MatchSet, current: float,
                               images: list[np.ndarray] | None = None,
                               source_group: int | None = None) -> RadiusCandidate:
        """Feature candidate when enough inliers, else the photometric fallback (needs images)."""
        p = self.params
        common: dict[str, Any] = dict(overlap=overlap.index, current=current, source_group=source_group,
                      accelerate_px=p.accelerate_px * self.px_scale, matches=matches)
        if matches.n_inliers >= p.min_matches:
            radii = self.radii if current in self.radii else (*self.radii, current)
            disp = matches.displacement
            if current not in self.radii:
                cam_l, cam_r = self.rig.cameras[overlap.left], self.rig.cameras[overlap.right]
                extra, _, _ = displacement_table(matches.rays_left, cam_l.center_body, matches.rays_right,
                                                 cam_r.center_body, self.grid, [current])
                disp = np.concatenate([disp, extra], axis=1)
            scores, counts = _scores_from_table(disp, matches.inliers, radii, p.percentile)
            bank_scores = {r: scores[r] for r in self.radii if counts[r] >= p.min_matches}
            if bank_scores and math.isfinite(scores[current]):
                best = min(bank_scores, key=bank_scores.__getitem__)
                improvement = scores[current] - bank_scores[best]
                radius = best if improvement >= p.min_improvement_px * self.px_scale else current
                return RadiusCandidate(radius=radius, scores=scores, n_matches=matches.n_inliers,
                                       source='features', improvement=float(improvement), best=best, **common)
        if images is not None:
            scores = self.photometric_scores(overlap, images)
            finite = {r: s for r, s in scores.items() if math.isfinite(s)}
            if finite:
                best = min(finite, key=finite.__getitem__)
                cur_score = scores.get(current, math.nan)
                if not math.isfinite(cur_score):  # current radius unscorable: any valid radius improves
                    improvement, radius = math.inf, best
                else:
                    improvement = cur_score - finite[best]
                    radius = best if improvement >= p.min_photometric_improvement else current
                return RadiusCandidate(radius=radius, scores=scores, n_matches=matches.n_inliers,
                                       source='photometric', improvement=float(improvement), best=best, **common)
        return RadiusCandidate(radius=current, scores=None, n_matches=matches.n_inliers, source='none',
                               improvement=0.0, **common)

    def photometric_scores(self, overlap: Overlap, images: list[np.ndarray]) -> dict[float, float]:
        """Median per-pixel cost over the band where both r-layers are valid, per bank radius."""
        img_l, img_r = images[overlap.left], images[overlap.right]
        scores = dict.fromkeys(self.radii, math.nan)
        if img_l is None or img_r is None:
            return scores
        cols = band_columns(overlap.centre_column, self.params.photometric_band_px * self.px_scale,
                            self.grid.width)
        for radius in self.radii:
            lay_l, lay_r = self.bank.layer(overlap.left, radius), self.bank.layer(overlap.right, radius)
            valid = lay_l.valid[:, cols] & lay_r.valid[:, cols]
            if valid.sum() < self.params.min_photometric_pixels:
                continue
            band_l = cv2.remap(img_l, np.ascontiguousarray(lay_l.map1[:, cols]),
                               np.ascontiguousarray(lay_l.map2[:, cols]), cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT)
            band_r = cv2.remap(img_r, np.ascontiguousarray(lay_r.map1[:, cols]),
                               np.ascontiguousarray(lay_r.map2[:, cols]), cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT)
            cost = np.asarray(self.cost_fn(band_l, band_r, valid))
            scores[radius] = float(np.median(cost[valid]))
        return scores


def pooled_candidate(candidates: dict[int, RadiusCandidate], current: float, params: RadiusParams,
                     px_scale: float) -> RadiusCandidate:
    """One radius for the whole panorama (Global Radius): S(r) over the inliers of every overlap.

    Needs `min_matches` pooled inliers; the fallback of an all-photometric set is the mean of the
    overlaps' photometric scores. The candidate's overlap index is -1.
    """
    sets = [c.matches for c in candidates.values() if c.matches is not None and c.matches.n_inliers]
    common: dict[str, Any] = dict(overlap=-1, current=current, accelerate_px=params.accelerate_px * px_scale,
                  source_group=next(iter(candidates.values())).source_group if candidates else None)
    if sum(m.n_inliers for m in sets) >= params.min_matches:
        radii = sets[0].radii
        table = np.concatenate([m.displacement[m.inliers] for m in sets])
        keep = np.ones(len(table), bool)
        scores, counts = _scores_from_table(table, keep, radii, params.percentile)
        usable = {r: scores[r] for r in radii if counts[r] >= params.min_matches}
        if usable and current in scores and math.isfinite(scores[current]):
            best = min(usable, key=usable.__getitem__)
            improvement = scores[current] - usable[best]
            radius = best if improvement >= params.min_improvement_px * px_scale else current
            return RadiusCandidate(radius=radius, scores=scores, n_matches=len(table), source='features',
                                   improvement=float(improvement), best=best, **common)
    photometric = [c.scores for c in candidates.values() if c.source == 'photometric' and c.scores]
    if photometric:
        scores = {r: float(np.nanmean([s.get(r, math.nan) for s in photometric])) for r in photometric[0]}
        finite = {r: s for r, s in scores.items() if math.isfinite(s)}
        if finite:
            best = min(finite, key=finite.__getitem__)
            improvement = scores.get(current, math.inf) - finite[best]
            radius = best if improvement >= params.min_photometric_improvement else current
            return RadiusCandidate(radius=radius, scores=scores, n_matches=0, source='photometric',
                                   improvement=float(improvement), best=best, **common)
    return RadiusCandidate(radius=current, scores=None, n_matches=0, source='none', improvement=0.0, **common)
