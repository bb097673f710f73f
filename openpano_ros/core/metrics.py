"""Evaluation metrics of the paper (Sec. V-A) that need no external models.

- `true_overlap_misalignment`: on the synthetic rig, for ERP pixels of the overlap bands where
  both layers are valid, the ERP distance between the true scene points the two layers show
  (each layer pixel is traced through its camera into the scene). Zero for a perfect warp.
  The bands are fixed: the overlap's 72-px half-band (at W = 1280) between elevations of
  +-60 degrees, since towards the poles ERP columns shrink to nothing and pixel distances there
  say little about visible misalignment.
- `akaze_overlap_errors`: the paper's geometry metric, mutual AKAZE matches between the two
  unblended layers inside the same fixed bands; the error is the match's ERP displacement
  (matches displaced by more than `max_error_px`, 64 px at W = 1280, are mismatches and dropped).
- `frame_summary` / `sequence_summary`: per-frame median and P90, summarized by their medians.
- `seam_rgb_difference`: mean absolute RGB difference of the two layers along the seam paths.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from openpano_ros.core.erp import wrapped_pixel_distance
from openpano_ros.core.overlap_bands import band_columns, scaled_px
from openpano_ros.core.projection_bank import Layer, ProjectionBank
from openpano_ros.core.synthetic import Pose, SyntheticScene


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


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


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
            band = np.ascontiguousarray(_gray(warped[camera])[np.ix_(rows, cols)])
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


def frame_summary(errors: Mapping[int, np.ndarray]) -> tuple[float, float]:
    """Median and P90 of one frame's errors pooled over the overlaps."""
    pooled = np.concatenate([e for e in errors.values() if e.size]) if errors else np.zeros(0)
    if not pooled.size:
        return float('nan'), float('nan')
    return float(np.median(pooled)), float(np.percentile(pooled, 90))


def sequence_summary(frames: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """Medians over frames of the per-frame median and P90 (the paper's summary)."""
    values = np.array(frames, dtype=np.float64).reshape(-1, 2)
    return float(np.nanmedian(values[:, 0])), float(np.nanmedian(values[:, 1]))


def seam_rgb_difference(warped: Sequence[np.ndarray], layers: Sequence[Layer], overlaps,
                        seams: Mapping[int, object], gains: np.ndarray | None = None) -> float:
    """Mean |I_left - I_right| (8-bit RGB units) on the seam pixels both cameras see."""
    diffs = []
    for overlap in overlaps:
        path = seams.get(overlap.index)
        if path is None:
            continue
        rows = np.arange(len(path.columns))
        cols = np.asarray(path.columns)
        both = layers[overlap.left].valid[rows, cols] & layers[overlap.right].valid[rows, cols]
        a = warped[overlap.left][rows[both], cols[both]].astype(np.float64)
        b = warped[overlap.right][rows[both], cols[both]].astype(np.float64)
        if gains is not None:
            a, b = a * gains[overlap.left], b * gains[overlap.right]
        diffs.append(np.abs(a - b).mean(axis=-1))
    pooled = np.concatenate(diffs) if diffs else np.zeros(0)
    return float(pooled.mean()) if pooled.size else float('nan')
