"""Evaluation metrics of the paper (Sec. V-A) that need no external models.

- `true_overlap_misalignment`: on the synthetic rig, for ERP pixels of the overlap bands where
  both layers are valid, the ERP distance between the true scene points the two layers show
  (each layer pixel is traced through its camera into the scene). Zero for a perfect warp.
  The bands are fixed: the overlap's 72-px half-band (at W = 1280) between elevations of
  +-60 degrees, since towards the poles ERP columns shrink to nothing and pixel distances there
  say little about visible misalignment.
- `true_erp_flow_misalignment`: on the synthetic rig, the dense optical flow from the true ERP to
  the output in the same bands, where the true ERP has texture: the misalignment a user sees
  against the true panorama (its floor at the true depth is the flow's own, ~0.1 px).
- `akaze_overlap_errors`: the paper's geometry metric, mutual AKAZE matches between the two
  unblended layers inside the same fixed bands; the error is the match's ERP displacement
  (matches displaced by more than `max_error_px`, 64 px at W = 1280, are mismatches and dropped).
- `frame_summary` / `sequence_summary`: per-frame median and P90, summarized by their medians.
- `seam_rgb_difference`: mean absolute RGB difference of the two layers along the seam paths;
  `seam_colour_differences` gives it together with the mean CIEDE2000 (`ciede2000`, vectorized,
  tested against scikit-image's `deltaE_ciede2000`; `rgb_to_lab` is sRGB / D65 like skimage).
- `worst_overlap_p90`: the largest per-overlap P90 of one frame (Table cross-site "Worst P90").
- `LineContinuity`: final-ERP line continuity across four fixed seam bands (definition in the
  class docstring), `pooled_continuity` / `per_output_continuity` pool its unit counts.
- `replay_policies` / `policy_ablation`: the same radius scores through the three temporal
  policies (Table adaptive-state): switches, accelerated / confirmed, suppression.
- `radius_depth_error`: on the synthetic rig, accepted radius against the true band depth.

Longer than most modules (~530 lines): every metric of the paper's evaluation tables, each
small, kept in one place so that the tables read from one module.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.depth.numerics import dis_flow
from openpano_ros.core.formation.estimate.radius import gray
from openpano_ros.core.geometry.erp import band_columns, rounded_column, scaled_px, wrapped_pixel_distance
from openpano_ros.core.geometry.projection_bank import Layer, ProjectionBank
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.sim import SyntheticScene


def _layer_scene_points(bank: ProjectionBank, camera: int, layer: Layer, rows: np.ndarray,
                        columns: np.ndarray, scene: SyntheticScene, pose: Pose) -> np.ndarray:
    """ERP positions (from the body origin) of the scene points a layer shows at (rows, columns)."""
    cam = bank.rig.cameras[camera]
    mapx, mapy = cv2.convertMaps(layer.map1, layer.map2, cv2.CV_32FC1)
    uv = np.stack([mapx[rows, columns], mapy[rows, columns]], -1).astype(np.float64)
    if cam.upside_down:
        uv = np.array([cam.width - 1, cam.height - 1]) - uv
    rays_cam, ok = cam.model.unproject(uv)
    rotation = cam.T_cam_body[:3, :3]
    dirs_world = rays_cam @ rotation @ pose.R_world_body.T
    origin_world = pose.R_world_body @ cam.center_body + pose.p_world_body
    _, depth = scene.trace(origin_world, dirs_world, pose)
    depth = np.where(ok, depth, np.inf).astype(np.float64)
    hits = origin_world + dirs_world * np.where(np.isfinite(depth), depth, 0.0)[:, None]
    body = (hits - pose.p_world_body) @ pose.R_world_body
    with np.errstate(invalid='ignore', divide='ignore'):
        positions = bank.grid.pixels(body / np.linalg.norm(body, axis=1, keepdims=True))
    positions[~(ok & np.isfinite(depth))] = np.nan
    return positions


def band_rows(grid, max_elevation_deg: float) -> np.ndarray:
    """ERP rows whose elevation is within +-max_elevation_deg."""
    _, phi = grid.angles(0, np.arange(grid.height))
    return np.flatnonzero(np.abs(phi) <= np.radians(max_elevation_deg))


def true_overlap_misalignment(bank: ProjectionBank, layers: Sequence[Layer], scene: SyntheticScene,
                              pose: Pose, half_width_px: float = 72.0, max_elevation_deg: float = 60.0,
                              step: int = 2) -> dict[int, np.ndarray]:
    """Per overlap, misalignment (ERP px) of every `step`-th band pixel both layers see."""
    width = bank.grid.width
    errors = {}
    for overlap in bank.overlaps:
        cols = band_columns(overlap.centre_column, scaled_px(half_width_px, width), width)[::step]
        rows = band_rows(bank.grid, max_elevation_deg)[::step]
        rr, cc = np.meshgrid(rows, cols, indexing='ij')
        both = layers[overlap.left].valid[rr, cc] & layers[overlap.right].valid[rr, cc]
        rr, cc = rr[both], cc[both]
        left = _layer_scene_points(bank, overlap.left, layers[overlap.left], rr, cc, scene, pose)
        right = _layer_scene_points(bank, overlap.right, layers[overlap.right], rr, cc, scene, pose)
        error = wrapped_pixel_distance(left, right, width)
        errors[overlap.index] = error[np.isfinite(error)]
    return errors


def true_erp_flow_misalignment(erp: np.ndarray, true_erp: np.ndarray, bank: ProjectionBank,
                               layers: Sequence[Layer], half_width_px: float = 72.0,
                               max_elevation_deg: float = 60.0, margin_px: float = 48.0,
                               texture_sigma_px: float = 3.0, min_texture: float = 1.0) -> dict[int, np.ndarray]:
    """Per overlap, the optical flow (ERP px) from the true ERP to the output at the band pixels
    both layers see and where flow is defined: the misalignment a user sees against the true panorama.

    Dense DIS flow (preset 'fine' of core.formation.estimate.depth.numerics: OpenCV's medium refined to full
    resolution) on grey band crops that reach `margin_px` beyond the band on each side. Flow counts
    where the true ERP has texture in two directions: the smaller eigenvalue of its structure
    tensor (Gaussian window `texture_sigma_px`) at least `min_texture` grey levels squared per
    pixel squared. Pixel lengths and the texture threshold are at W = 1280 and scale with the ERP
    width.
    """
    width = bank.grid.width
    rows = band_rows(bank.grid, max_elevation_deg)
    half, margin = int(round(scaled_px(half_width_px, width))), int(round(scaled_px(margin_px, width)))
    sigma, threshold = scaled_px(texture_sigma_px, width), min_texture * (1280.0 / width) ** 2
    flow = dis_flow('fine')
    inner = slice(margin, margin + 2 * half + 1)
    errors = {}
    for overlap in bank.overlaps:
        cols = band_columns(overlap.centre_column, half + margin, width)
        truth, output = (np.ascontiguousarray(gray(image)[np.ix_(rows, cols)]) for image in (true_erp, erp))
        magnitude = np.linalg.norm(flow.calc(truth, output, None), axis=2)[:, inner]
        textured = _smaller_structure_eigenvalue(truth, sigma)[:, inner] >= threshold
        both = (layers[overlap.left].valid & layers[overlap.right].valid)[np.ix_(rows, cols[inner])]
        errors[overlap.index] = magnitude[both & textured].astype(np.float64)
    return errors


def _smaller_structure_eigenvalue(image: np.ndarray, sigma: float) -> np.ndarray:
    """Smaller eigenvalue of the structure tensor (grey levels squared / px squared) per pixel."""
    grey = image.astype(np.float32)
    gx, gy = cv2.Sobel(grey, cv2.CV_32F, 1, 0) / 8.0, cv2.Sobel(grey, cv2.CV_32F, 0, 1) / 8.0
    xx, yy, xy = (cv2.GaussianBlur(v, (0, 0), sigma) for v in (gx * gx, gy * gy, gx * gy))
    return 0.5 * (xx + yy - np.sqrt((xx - yy) ** 2 + 4.0 * xy * xy))


def akaze_overlap_errors(warped: Sequence[np.ndarray], layers: Sequence[Layer], bank: ProjectionBank,
                         half_width_px: float = 72.0, max_elevation_deg: float = 60.0,
                         max_error_px: float = 64.0) -> dict[int, np.ndarray]:
    """Per overlap, ERP displacement (px) of mutual AKAZE matches between the two layers' bands."""
    width = bank.grid.width
    rows = band_rows(bank.grid, max_elevation_deg)
    detector = cv2.AKAZE_create()
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    errors = {}
    for overlap in bank.overlaps:
        cols = band_columns(overlap.centre_column, scaled_px(half_width_px, width), width)
        both = (layers[overlap.left].valid & layers[overlap.right].valid)[np.ix_(rows, cols)]
        mask = cv2.erode(both.astype(np.uint8) * 255, np.ones((5, 5), np.uint8))
        found = []
        for camera in (overlap.left, overlap.right):
            band = np.ascontiguousarray(gray(warped[camera])[np.ix_(rows, cols)])
            found.append(detector.detectAndCompute(band, mask))
        (kp_a, des_a), (kp_b, des_b) = found
        if des_a is None or des_b is None:
            errors[overlap.index] = np.zeros(0)
            continue
        matches = matcher.match(des_a, des_b)
        a = np.array([kp_a[m.queryIdx].pt for m in matches]).reshape(-1, 2)
        b = np.array([kp_b[m.trainIdx].pt for m in matches]).reshape(-1, 2)
        error = np.linalg.norm(a - b, axis=1)
        errors[overlap.index] = error[error <= scaled_px(max_error_px, width)]
    return errors


def worst_overlap_p90(errors: Mapping[int, np.ndarray], min_matches: int = 1) -> float:
    """Largest P90 over the overlaps of one frame with at least `min_matches` matches (NaN if none)."""
    p90 = [float(np.percentile(e, 90)) for e in errors.values() if e.size >= max(1, min_matches)]
    return max(p90) if p90 else float('nan')


def frame_summary(errors: Mapping[int, np.ndarray]) -> tuple[float, float]:
    """Median and P90 of one frame's errors pooled over the overlaps."""
    pooled = np.concatenate([e for e in errors.values() if e.size]) if errors else np.zeros(0)
    if not pooled.size:
        return float('nan'), float('nan')
    return float(np.median(pooled)), float(np.percentile(pooled, 90))


def sequence_summary(frames: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """Medians over frames of the per-frame median and P90 (the paper's summary)."""
    values = np.array(frames, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(values).any():
        return float('nan'), float('nan')
    return float(np.nanmedian(values[:, 0])), float(np.nanmedian(values[:, 1]))


def nan_median(values: Iterable[float]) -> float:
    """Median of the finite values (NaN when there are none)."""
    v = np.asarray(list(values), dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float('nan')


def seam_colour_pairs(warped: Sequence[np.ndarray], layers: Sequence[Layer], overlaps,
                      seams: Mapping[int, object], gains: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float RGB of the left and right layers on the seam pixels both cameras see (gains applied)."""
    lefts, rights = [], []
    for overlap in overlaps:
        path = seams.get(overlap.index)
        if path is None:
            continue
        cols = np.asarray(path.columns)
        rows = np.arange(len(cols))
        both = layers[overlap.left].valid[rows, cols] & layers[overlap.right].valid[rows, cols]
        a = warped[overlap.left][rows[both], cols[both]].astype(np.float64).reshape(-1, 3)
        b = warped[overlap.right][rows[both], cols[both]].astype(np.float64).reshape(-1, 3)
        if gains is not None:
            a, b = a * gains[overlap.left], b * gains[overlap.right]
        lefts.append(a)
        rights.append(b)
    if not lefts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(lefts), np.concatenate(rights)


def seam_rgb_difference(warped: Sequence[np.ndarray], layers: Sequence[Layer], overlaps,
                        seams: Mapping[int, object], gains: np.ndarray | None = None) -> float:
    """Mean |I_left - I_right| (8-bit RGB units) on the seam pixels both cameras see."""
    a, b = seam_colour_pairs(warped, layers, overlaps, seams, gains)
    return float(np.abs(a - b).mean()) if a.size else float('nan')


def seam_colour_differences(warped: Sequence[np.ndarray], layers: Sequence[Layer], overlaps,
                            seams: Mapping[int, object], gains: np.ndarray | None = None) -> tuple[float, float]:
    """(mean |RGB difference|, mean CIEDE2000) of the two layers on the seam pixels both see.

    Gain-corrected values are clipped to [0, 255] before the Lab conversion (what a display shows).
    """
    a, b = seam_colour_pairs(warped, layers, overlaps, seams, gains)
    if not a.size:
        return float('nan'), float('nan')
    rgb = float(np.abs(a - b).mean())
    lab_a, lab_b = rgb_to_lab(np.clip(a, 0, 255) / 255.0), rgb_to_lab(np.clip(b, 0, 255) / 255.0)
    return rgb, float(ciede2000(lab_a, lab_b).mean())


# ------------------------------------------------------------------------------------ CIEDE2000
_SRGB_TO_XYZ = np.array([[0.412453, 0.357580, 0.180423],
                         [0.212671, 0.715160, 0.072169],
                         [0.019334, 0.119193, 0.950227]])  # the matrix scikit-image uses
_D65_WHITE = np.array([0.95047, 1.0, 1.08883])


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] (..., 3) -> CIE L*a*b* (D65, 2-degree observer), as `skimage.color.rgb2lab`."""
    c = np.asarray(rgb, dtype=np.float64)
    linear = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    xyz = (linear @ _SRGB_TO_XYZ.T) / _D65_WHITE
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16.0 / 116.0)
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    return np.stack([116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)], axis=-1)


def ciede2000(lab1: np.ndarray, lab2: np.ndarray, kL: float = 1.0, kC: float = 1.0,
              kH: float = 1.0) -> np.ndarray:
    """CIEDE2000 colour difference of L*a*b* arrays (..., 3), vectorized (Sharma et al. 2005)."""
    lab1, lab2 = np.asarray(lab1, np.float64), np.asarray(lab2, np.float64)
    L1, a1, b1 = lab1[..., 0], lab1[..., 1], lab1[..., 2]
    L2, a2, b2 = lab2[..., 0], lab2[..., 1], lab2[..., 2]
    c_bar = 0.5 * (np.hypot(a1, b1) + np.hypot(a2, b2))
    c7 = c_bar ** 7
    g = 0.5 * (1.0 - np.sqrt(c7 / (c7 + 25.0 ** 7)))
    a1p, a2p = a1 * (1.0 + g), a2 * (1.0 + g)
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.mod(np.arctan2(b1, a1p), 2 * np.pi)
    h2p = np.mod(np.arctan2(b2, a2p), 2 * np.pi)
    chroma = c1p * c2p
    dh = h2p - h1p
    dh = np.where(dh > np.pi, dh - 2 * np.pi, np.where(dh < -np.pi, dh + 2 * np.pi, dh))
    dh = np.where(chroma == 0, 0.0, dh)
    dL, dC = L2 - L1, c2p - c1p
    dH = 2.0 * np.sqrt(chroma) * np.sin(dh / 2.0)
    L_bar, cp_bar = 0.5 * (L1 + L2), 0.5 * (c1p + c2p)
    h_sum = h1p + h2p
    h_bar = np.where(np.abs(h1p - h2p) <= np.pi, 0.5 * h_sum,
                     np.where(h_sum < 2 * np.pi, 0.5 * (h_sum + 2 * np.pi), 0.5 * (h_sum - 2 * np.pi)))
    h_bar = np.where(chroma == 0, h_sum, h_bar)
    t = (1.0 - 0.17 * np.cos(h_bar - np.radians(30)) + 0.24 * np.cos(2 * h_bar)
         + 0.32 * np.cos(3 * h_bar + np.radians(6)) - 0.20 * np.cos(4 * h_bar - np.radians(63)))
    d_theta = np.radians(30) * np.exp(-(((np.degrees(h_bar) - 275.0) / 25.0) ** 2))
    cp7 = cp_bar ** 7
    r_c = 2.0 * np.sqrt(cp7 / (cp7 + 25.0 ** 7))
    l50 = (L_bar - 50.0) ** 2
    s_l = 1.0 + 0.015 * l50 / np.sqrt(20.0 + l50)
    s_c = 1.0 + 0.045 * cp_bar
    s_h = 1.0 + 0.015 * cp_bar * t
    r_t = -np.sin(2.0 * d_theta) * r_c
    l_term, c_term, h_term = dL / (kL * s_l), dC / (kC * s_c), dH / (kH * s_h)
    return np.sqrt(np.maximum(l_term ** 2 + c_term ** 2 + h_term ** 2 + r_t * c_term * h_term, 0.0))


# ------------------------------------------------------------------------------ line continuity
@dataclass(frozen=True)
class LineParams:
    """Line-continuity settings; pixel values are at W = 1280 and scale with the ERP width.

    The band is fixed at the overlap centre (the same columns for every method, so counts compare
    across methods); a method whose seam lies elsewhere is judged on what it renders there.
    """

    band_half_px: float = 24.0  # fixed seam band: overlap centre column +- this
    margin_px: float = 48.0  # side zones left and right of the band
    approach_px: float = 24.0  # a structure reaches at least this far past a band edge into a side zone
    beyond_px: float = 8.0  # preserved: it also reaches this far past the other band edge
    min_length_px: float = 16.0  # shortest LSD segment that counts
    max_angle_deg: float = 60.0  # steepest segment (from horizontal) that can cross a vertical seam
    angle_tol_deg: float = 8.0  # continuation: direction difference of consecutive pieces
    offset_tol_px: float = 3.0  # continuation: perpendicular offset of the facing endpoints
    max_gap_px: float = 24.0  # continuation: largest horizontal gap between consecutive pieces
    max_elevation_deg: float = 60.0


@dataclass(frozen=True)
class UnitCount:
    """One seam-frame unit: pooled counts of one fixed seam band in one final ERP."""

    overlap: int
    structures: int
    preserved: int

    @property
    def continuity(self) -> float:
        return self.preserved / self.structures if self.structures else float('nan')


class LineContinuity:
    """Final-ERP line continuity across four fixed seam bands (paper Sec. V-A, Fig. task-level).

    Fixed seam band of overlap p: columns c_p +- `band_half_px` (c_p the overlap centre column),
    rows between elevations +-`max_elevation_deg`;
    side zones: the `margin_px` columns left and right of it. LSD runs on the grey final ERP over
    band plus side zones; segments shorter than `min_length_px` or steeper than `max_angle_deg`
    from horizontal (nearly parallel to the seam) are dropped.

    Continuation: piece b continues piece a when both have the same polarity (bright side), b
    starts right of a's start, the horizontal gap
    from a's right end to b's left end is at most `max_gap_px` (overlapping pieces allowed),
    their directions differ by at most `angle_tol_deg`, and each facing endpoint lies within
    `offset_tol_px` (perpendicular) of the other piece's line. A *structure* is a connected
    chain of continuing pieces (curved ERP lines chain piecewise).

    Unit = one band of one frame. A chain is a *structure unit* when it overlaps the band and
    reaches at least `approach_px` past one of the band edges into a side zone (a line that
    enters the band from a side); it is *preserved* when it also reaches `beyond_px` past the
    other edge (it continues across the band, hence across any seam inside it). A seam that offsets
    a line by more than the tolerances cuts its chain: two structure units, none preserved.
    Chains wholly inside the band are not structures. Pooled continuity = sum(preserved) /
    sum(structures) over units; units with zero structures count in neither (excluded).
    """

    def __init__(self, grid, centre_columns: Sequence[float] | Mapping[int, float],
                 params: LineParams = LineParams()) -> None:
        self.params, self.width = params, grid.width
        if not isinstance(centre_columns, Mapping):
            centre_columns = dict(enumerate(centre_columns))
        self.centres = {int(k): float(v) for k, v in centre_columns.items()}
        w = grid.width
        self.half = int(round(scaled_px(params.band_half_px, w)))
        self.margin = int(round(scaled_px(params.margin_px, w)))
        self.rows = band_rows(grid, params.max_elevation_deg)
        self._lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)

    @classmethod
    def for_bank(cls, bank: ProjectionBank, params: LineParams = LineParams()) -> 'LineContinuity':
        return cls(bank.grid, {o.index: o.centre_column for o in bank.overlaps}, params)

    def _scaled(self, pixels: float) -> float:
        return scaled_px(pixels, self.width)

    def window(self, erp: np.ndarray, overlap: int) -> tuple[np.ndarray, int, int]:
        """Grey window of band plus side zones; band start and end columns in the window."""
        centre = rounded_column(self.centres[overlap])
        start = centre - self.half - self.margin
        cols = np.mod(np.arange(start, centre + self.half + self.margin + 1), self.width)
        grey = gray(erp)[self.rows[0]:self.rows[-1] + 1][:, cols]
        return np.ascontiguousarray(grey), self.margin, self.margin + 2 * self.half

    def segments(self, grey: np.ndarray) -> np.ndarray:
        """LSD segments (N, 5) as x1, y1, x2, y2, polarity with x1 <= x2, filtered by length and angle.

        Polarity (0 / 1) is the side of the segment the brighter region lies on (LSD orients each
        segment by its gradient): the two edges of a thin line have opposite polarity.
        """
        found = self._lsd.detect(grey)[0]
        if found is None:
            return np.zeros((0, 5))
        seg = found.reshape(-1, 4).astype(np.float64)
        swap = seg[:, 0] > seg[:, 2]
        seg[swap] = seg[swap][:, [2, 3, 0, 1]]
        seg = np.column_stack([seg, swap.astype(np.float64)])
        dx, dy = seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]
        length = np.hypot(dx, dy)
        angle = np.degrees(np.arctan2(np.abs(dy), dx))
        keep = (length >= self._scaled(self.params.min_length_px)) & (angle <= self.params.max_angle_deg)
        return seg[keep]

    def chains(self, segments: np.ndarray) -> np.ndarray:
        """Chain label of every segment (connected components of the continuation relation)."""
        n = len(segments)
        if n == 0:
            return np.zeros(0, np.int64)
        p = self.params
        x1, y1, x2, y2 = segments[:, :4].T
        polarity = segments[:, 4] if segments.shape[1] > 4 else np.zeros(n)
        dx, dy = x2 - x1, y2 - y1
        length = np.maximum(np.hypot(dx, dy), 1e-9)
        theta = np.arctan2(dy, dx)
        # a: rows, b: columns; b continues a
        gap = x1[None, :] - x2[:, None]
        overlap_allowed = np.minimum(dx[:, None], dx[None, :])
        dtheta = np.abs(theta[:, None] - theta[None, :]) % np.pi
        dtheta = np.degrees(np.minimum(dtheta, np.pi - dtheta))

        def distance(px, py, k):  # point (px, py) to the line of segment k, broadcast a x b
            return np.abs(dx[k] * (py - y1[k]) - dy[k] * (px - x1[k])) / length[k]
        a_idx, b_idx = np.arange(n)[:, None], np.arange(n)[None, :]
        offset = np.maximum(distance(x1[None, :], y1[None, :], a_idx), distance(x2[:, None], y2[:, None], b_idx))
        linked = ((x1[None, :] >= x1[:, None]) & (polarity[None, :] == polarity[:, None])
                  & (gap <= self._scaled(p.max_gap_px)) & (gap >= -overlap_allowed)
                  & (dtheta <= p.angle_tol_deg) & (offset <= self._scaled(p.offset_tol_px)))
        np.fill_diagonal(linked, False)
        labels = np.arange(n)

        def find(i):
            while labels[i] != i:
                labels[i] = labels[labels[i]]
                i = labels[i]
            return i
        for i, j in zip(*np.nonzero(linked)):
            ri, rj = find(i), find(j)
            if ri != rj:
                labels[max(ri, rj)] = min(ri, rj)
        return np.array([find(i) for i in range(n)])

    def count_window(self, segments: np.ndarray, band_start: float, band_end: float) -> tuple[int, int]:
        """(structures, preserved) of one band's segments (window columns)."""
        if not len(segments):
            return 0, 0
        labels = self.chains(segments)
        approach, beyond = self._scaled(self.params.approach_px), self._scaled(self.params.beyond_px)
        structures = preserved = 0
        for label in np.unique(labels):
            chain = segments[labels == label]
            lo, hi = chain[:, 0].min(), chain[:, 2].max()
            if hi < band_start or lo > band_end:
                continue  # does not touch the band
            left, right = band_start - lo, hi - band_end  # reach into the side zones
            if max(left, right) >= approach:
                structures += 1
                preserved += bool(min(left, right) >= beyond)
        return structures, preserved

    def units(self, erp: np.ndarray) -> list[UnitCount]:
        """One `UnitCount` per fixed seam band of a final ERP."""
        out = []
        for overlap in sorted(self.centres):
            grey, start, end = self.window(erp, overlap)
            structures, preserved = self.count_window(self.segments(grey), start, end)
            out.append(UnitCount(overlap, structures, preserved))
        return out

    def __call__(self, erp: np.ndarray) -> float:
        """Continuity of one ERP pooled over its bands (NaN if no band has a structure)."""
        return pooled_continuity(self.units(erp))


def pooled_continuity(units: Iterable[UnitCount]) -> float:
    """Sum of preserved / sum of structure units; zero-structure units count in neither (NaN if none)."""
    units = list(units)
    structures = sum(u.structures for u in units)
    return sum(u.preserved for u in units) / structures if structures else float('nan')


def per_output_continuity(frames: Iterable[Sequence[UnitCount]]) -> list[float]:
    """Per output (frame) continuity pooled over its bands; outputs with zero support omitted."""
    values = [pooled_continuity(units) for units in frames]
    return [v for v in values if math.isfinite(v)]


# ------------------------------------------------------------------------ temporal-policy ablation
def rebased_candidate(candidate, current: float, min_improvement: float, min_photometric_improvement: float):
    """The candidate a selector would have proposed from the same scores with `current` accepted.

    Scores S_p(r) of a frame do not depend on the accepted radius; only the proposal ("keep
    current" unless the best radius improves on `current` by the margin) and the improvement do.
    """
    if candidate.source == 'none' or not candidate.scores or candidate.best is None:
        return replace(candidate, radius=current, current=current, improvement=0.0)
    score = candidate.scores.get(current, math.nan)
    best = candidate.best
    if not math.isfinite(score):
        if candidate.source == 'photometric':
            return replace(candidate, radius=best, current=current, improvement=math.inf)
        return replace(candidate, radius=current, current=current, improvement=0.0)
    improvement = score - candidate.scores[best]
    margin = min_photometric_improvement if candidate.source == 'photometric' else min_improvement
    return replace(candidate, radius=best if improvement >= margin else current, current=current,
                   improvement=float(improvement))


def replay_policies(stream: Sequence[tuple[int, Mapping[int, object]]], overlaps: Sequence[int],
                    min_improvement: float, min_photometric_improvement: float,
                    policies: Sequence[str] = ('immediate', 'two_confirmation', 'ours'),
                    initial_radius: float = 30.0) -> dict[str, tuple[object, np.ndarray]]:
    """Each policy on the same per-frame scores [(group, {overlap: candidate})], candidates rebased
    on that policy's own accepted radius. Returns per policy its `RadiusStates` and the accepted
    states after every retained frame, (T, P) in `overlaps` order."""
    from openpano_ros.core.formation.estimate.temporal_policy import RadiusStates

    out = {}
    for name in policies:
        states = RadiusStates(name, overlaps, initial_radius)
        history = []
        for group, candidates in stream:
            radii = states.radii
            rebased = {p: rebased_candidate(c, radii[p], min_improvement, min_photometric_improvement)
                       for p, c in candidates.items() if p in radii}
            states.observe(rebased, group)
            history.append([states.radii[p] for p in overlaps])
        out[name] = (states, np.array(history, dtype=np.float64).reshape(-1, len(overlaps)))
    return out


@dataclass(frozen=True)
class PolicyAblation:
    """Table adaptive-state counts: switches per policy, Ours' accelerated / confirmed events."""

    switches: dict[str, int]
    accelerated: int
    confirmed: int
    other: int
    opportunities: int
    events: dict[str, object] = field(default_factory=dict)  # per policy: SwitchSummary of its events

    @property
    def suppression(self) -> float:
        from openpano_ros.core.formation.estimate.temporal_policy import suppression
        return suppression(self.switches.get('ours', 0), self.switches.get('immediate', 0))

    @property
    def accelerated_fraction(self) -> float:
        total = self.accelerated + self.confirmed
        return self.accelerated / total if total else float('nan')


def policy_ablation(replayed: Mapping[str, tuple[object, np.ndarray]]) -> PolicyAblation:
    """Switch counts (state changes between consecutive retained frames, pooled over overlaps,
    first frame none) and the paper's classification of Ours' transitions."""
    from openpano_ros.core.formation.estimate.temporal_policy import (
        classify_transitions,
        count_switches,
        state_switches,
    )

    # the state before the first retained frame is the initial radius: prepend it so that a switch
    # accepted at the first retained frame counts too
    hist = {name: np.vstack([np.full((1, h.shape[1]), 30.0), h]) if len(h) else h
            for name, (_, h) in replayed.items()}
    switches = {name: state_switches(h) for name, h in hist.items()}
    cls = {'accelerated': 0, 'confirmed': 0, 'other': 0}
    if all(k in hist for k in ('ours', 'immediate', 'two_confirmation')):
        cls = classify_transitions(hist['ours'], hist['immediate'], hist['two_confirmation'])
    first = next(iter(hist.values()), np.zeros((0, 0)))
    opportunities = max(first.shape[0] - 1, 0) * first.shape[1]  # retained frames x overlaps
    events = {name: count_switches(states.events) for name, (states, _) in replayed.items()}
    return PolicyAblation(switches, cls['accelerated'], cls['confirmed'], cls['other'], opportunities, events)


def radius_depth_error(radii: Mapping[int, float], bank: ProjectionBank, depth: np.ndarray,
                       half_width_px: float = 72.0, max_elevation_deg: float = 60.0) -> dict[int, float]:
    """Per overlap |1/r - 1/d| (1/m): accepted radius r against the median true depth d of its band."""
    width = bank.grid.width
    rows = band_rows(bank.grid, max_elevation_deg)
    out = {}
    for overlap in bank.overlaps:
        cols = band_columns(overlap.centre_column, scaled_px(half_width_px, width), width)
        d = depth[np.ix_(rows, cols)]
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            out[overlap.index] = abs(1.0 / radii.get(overlap.index, 30.0) - 1.0 / float(np.median(d)))
    return out
