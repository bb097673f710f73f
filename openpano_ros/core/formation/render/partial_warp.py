"""Partial warps: remap each camera only where seam search and two-band fusion read its layer.

With the overlaps forming a ring, camera j (right camera of overlap p, left camera of overlap q)
is read in the columns from round(c_p) - B - m to round(c_q) + B + m, B the widest seam half-band
and m how far beyond a seam the fusion reads (feathers and low band), and wherever a camera that
may own the pixel is invalid (the fusion's confidence fallback reads every valid camera there).
The core, warped before the seam search, is all of that except the m margin columns beyond each
seam band; a margin strip is warped after the search only when the seam comes within m of that
band edge (`margin_needed`), which a seam held near its overlap centre rarely does. The core is
about 44 % of the ERP per camera at 1280x640. Outside, a layer buffer keeps stale values. Without
a ring every pixel is warped.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.formation.render.ownership import ring_neighbours
from openpano_ros.core.geometry.erp import rounded_column
from openpano_ros.core.geometry.projection_bank import Layer, Overlap

STRIP_ROWS = 32  # row strips for the pixels outside the full-height columns
MERGE_GAP = 16  # runs of needed columns closer than this are warped as one


@dataclass(frozen=True, eq=False)
class _Rect:
    rows: slice
    cols: slice
    map1: np.ndarray
    map2: np.ndarray


def column_span(start: int, stop: int, width: int) -> np.ndarray:
    """Flags (W,) of the circular columns start .. stop (inclusive, increasing longitude)."""
    flags = np.zeros(width, np.bool_)
    if stop - start + 1 >= width:
        flags[:] = True
    else:
        flags[np.mod(np.arange(start, stop + 1), width)] = True
    return flags


def needed_masks(overlaps: Sequence[Overlap], valid_masks: Sequence[np.ndarray], band: int,
                 margin: int) -> tuple[list[np.ndarray], dict[tuple[int, int], np.ndarray]]:
    """Per camera, the core pixels (H, W) bool the seams and the fusion may read (all without a
    ring), and per (overlap index, camera) the pixels of its margin strip: the `margin` columns
    beyond the half-band `band` on that camera's side of the overlap centre (none without a ring).
    """
    n = len(valid_masks)
    height, width = valid_masks[0].shape
    ring = ring_neighbours(overlaps, n)
    if ring is None:
        return [np.ones((height, width), np.bool_) for _ in range(n)], {}
    as_right, as_left = ring
    reach, columns, cores, strips = band + margin, [], [], {}
    for camera in range(n):
        first = rounded_column(as_right[camera].centre_column)
        last = rounded_column(as_left[camera].centre_column)
        last += width if last < first else 0
        columns.append(column_span(first - reach, last + reach, width))
        core = column_span(first - band, last + band, width)
        cores.append(core)
        for overlap, start in ((as_right[camera], first - reach), (as_left[camera], last + band + 1)):
            strips[overlap.index, camera] = column_span(start, start + margin - 1, width) & ~core
    owner_invalid = np.zeros((height, width), np.bool_)
    for camera in range(n):
        owner_invalid |= columns[camera][None, :] & ~valid_masks[camera]
    fallback = [owner_invalid & valid_masks[c] for c in range(n)]
    core_masks = [cores[c][None, :] | fallback[c] for c in range(n)]
    strip_masks = {(p, c): strip[None, :] & ~fallback[c] for (p, c), strip in strips.items()}
    return core_masks, {key: mask for key, mask in strip_masks.items() if mask.any()}


def margin_needed(overlap: Overlap, camera: int, seam_columns: np.ndarray, width: int, band: int,
                  margin: int) -> bool:
    """Whether the fusion reads `camera` beyond the seam band of `overlap`: the seam comes within
    `margin` columns of the band edge on that camera's side."""
    centre = rounded_column(overlap.centre_column)
    offsets = np.mod(np.asarray(seam_columns) - centre + width // 2, width) - width // 2
    if camera == overlap.right:
        return int(offsets.min()) - margin < -band
    return int(offsets.max()) + margin > band


def flag_runs(flags: np.ndarray, merge_gap: int) -> list[tuple[int, int]]:
    """[start, stop) runs of True in a 1-D array, gaps shorter than `merge_gap` bridged."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], flags.astype(np.int8), [0]))))
    runs: list[tuple[int, int]] = []
    for start, stop in zip(edges[::2], edges[1::2]):
        if runs and start - runs[-1][1] < merge_gap:
            runs[-1] = (runs[-1][0], int(stop))
        else:
            runs.append((int(start), int(stop)))
    return runs


class PartialWarp:
    """One camera's layer, remapped over the rectangles covering its needed pixels."""

    def __init__(self, layer: Layer, needed: np.ndarray) -> None:
        if needed.shape != layer.valid.shape:
            raise ValueError(f'needed mask {needed.shape} does not match the layer {layer.valid.shape}')
        self.layer = layer
        height = needed.shape[0]
        full = np.asarray(needed.all(axis=0))
        rects = [(slice(0, height), slice(a, b)) for a, b in flag_runs(full, MERGE_GAP)]
        rest = needed & ~full[None, :]
        for top in range(0, height, STRIP_ROWS):
            rows = slice(top, min(top + STRIP_ROWS, height))
            rects += [(rows, slice(a, b)) for a, b in flag_runs(np.asarray(rest[rows].any(axis=0)), MERGE_GAP)]
        self.rects = [_Rect(r, c, np.ascontiguousarray(layer.map1[r, c]), np.ascontiguousarray(layer.map2[r, c]))
                      for r, c in rects]
        self.fraction = sum((r.rows.stop - r.rows.start) * (r.cols.stop - r.cols.start) for r in self.rects) \
            / needed.size

    def warp(self, image: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """Write the layer's warp of `image` into `dst` (H, W[, C]) over the needed rectangles."""
        for rect in self.rects:
            cv2.remap(image, rect.map1, rect.map2, cv2.INTER_LINEAR, dst=dst[rect.rows, rect.cols],
                      borderMode=cv2.BORDER_CONSTANT)
        return dst
