"""Who owns which ERP pixel of a seam-controlled fusion, and its feathers (paper Sec. IV-B).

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
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from openpano_ros.core.formation.render.seams import SeamPath
from openpano_ros.core.geometry.erp import rounded_column


def _seam_columns(seams, overlap) -> np.ndarray | None:
    if seams is None:
        return None
    if isinstance(seams, Mapping):
        path = seams.get(overlap.index)
    else:
        path = seams[overlap.index] if overlap.index < len(seams) else None
    if path is None:
        return None
    return np.asarray(path.columns if isinstance(path, SeamPath) else path)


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


def confidence_owner(valid_masks, fallback_weights) -> np.ndarray:
    scores = np.stack([np.where(v, w if w is not None else 1.0, -1.0).astype(np.float32)
                       for v, w in zip(valid_masks, fallback_weights)])
    owner = np.argmax(scores, axis=0)
    owner[scores.max(axis=0) < 0] = -1
    return owner
