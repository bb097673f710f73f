"""Geometric alignment of the overlap bands (paper Sec. V-A).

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
- `radius_depth_error`: on the synthetic rig, accepted radius against the true band depth.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.depth.numerics import dis_flow
from openpano_ros.core.formation.estimate.radius import gray
from openpano_ros.core.geometry.erp import band_columns, scaled_px, wrapped_pixel_distance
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
        # cv2's stubs make calc's flow argument required; None (OpenCV allocates it) is the documented call
        estimate = flow.calc(truth, output, None)  # pyright: ignore[reportCallIssue, reportArgumentType]
        magnitude = np.linalg.norm(estimate, axis=2)[:, inner]
        textured = _smaller_structure_eigenvalue(truth, sigma)[:, inner] >= threshold
        both = (layers[overlap.left].valid & layers[overlap.right].valid)[np.ix_(rows, cols[inner])]
        errors[overlap.index] = magnitude[both & textured].astype(np.float64)
    return errors


def _smaller_structure_eigenvalue(image: np.ndarray, sigma: float) -> np.ndarray:
    """Smaller eigenvalue of the structure tensor (grey levels squared / px squared) per pixel."""
    grey = image.astype(np.float32)
    gx: np.ndarray = cv2.Sobel(grey, cv2.CV_32F, 1, 0) / 8.0
    gy: np.ndarray = cv2.Sobel(grey, cv2.CV_32F, 0, 1) / 8.0
    xx, yy, xy = (cv2.GaussianBlur(v, (0, 0), sigma) for v in (gx * gx, gy * gy, gx * gy))
    return 0.5 * (xx + yy - np.sqrt((xx - yy) ** 2 + 4.0 * xy * xy))


def akaze_overlap_errors(warped: Sequence[np.ndarray], layers: Sequence[Layer], bank: ProjectionBank,
                         half_width_px: float = 72.0, max_elevation_deg: float = 60.0,
                         max_error_px: float = 64.0) -> dict[int, np.ndarray]:
    """Per overlap, ERP displacement (px) of mutual AKAZE matches between the two layers' bands."""
    width = bank.grid.width
    rows = band_rows(bank.grid, max_elevation_deg)
    detector = cv2.AKAZE.create()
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
