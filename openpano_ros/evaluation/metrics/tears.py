"""Tears: a measure of formation defects that needs no ground truth.

A layer tears where its composed remap jumps in the source image between two neighbouring
output pixels while the source image has no edge there: the ERP then shows a piece of the image
pasted beside one from elsewhere (a wall's stripe on the floor, a broken line) although nothing
in the camera's view ends there. A real occlusion edge also makes the remap jump, but where the
occluder ends the source image has an edge, so it is not counted.

Per overlap band (the fixed bands of the other metrics: 72 px half-band at W = 1280, elevations
within +-60 degrees) and per camera of the pair: the step of a pixel's source coordinates to its
right (lower) neighbour, less the 30 m base layer's step, is its excess step; a pixel tears where
its excess step exceeds `jump_px` source pixels and differs by as much from the mean of its two
neighbours' along the same axis (a step, not a ramp: the raised-cosine transition of a radius band
spreads its shift over several pixels and does not tear) and the source image's gradient
magnitude, sampled through the layer at both pixels of the step, stays below `edge_grey_per_px`.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.radius import gray
from openpano_ros.core.geometry.erp import band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import Layer, ProjectionBank
from openpano_ros.evaluation.metrics.alignment import band_rows

TEAR_JUMP_PX = 1.0  # source pixels of a step beyond its neighbours' (both less the base layer's)
EDGE_GREY_PER_PX = 8.0  # source gradient (grey levels per pixel) at or above which a jump is an edge


def source_coordinates(layer: Layer, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(len(rows), len(columns), 2) float32 source pixel coordinates of a layer's remap."""
    map1, map2 = layer.map1[np.ix_(rows, columns)], layer.map2[np.ix_(rows, columns)]
    x, y = cv2.convertMaps(np.ascontiguousarray(map1), np.ascontiguousarray(map2), cv2.CV_32FC1)
    return np.stack([x, y], axis=-1)


def _source_gradient(image: np.ndarray) -> np.ndarray:
    """Grey-level gradient magnitude per pixel of a camera image (float32)."""
    grey = gray(image).astype(np.float32)
    gx, gy = (cv2.Sobel(grey, cv2.CV_32F, dx, dy, ksize=3, scale=1 / 8) for dx, dy in ((1, 0), (0, 1)))
    return cv2.magnitude(gx, gy)


def layer_tears(layer: Layer, base: Layer, image: np.ndarray, rows: np.ndarray, columns: np.ndarray,
                jump_px: float = TEAR_JUMP_PX, edge_grey_per_px: float = EDGE_GREY_PER_PX
                ) -> tuple[np.ndarray, np.ndarray]:
    """Tear pixels (bool) of one layer over the band `rows` x `columns` (in ERP order, so a
    wrapped band's columns are neighbours), and where the layer is valid there."""
    coords, base_coords = source_coordinates(layer, rows, columns), source_coordinates(base, rows, columns)
    valid = layer.valid[np.ix_(rows, columns)]
    map_x, map_y = (np.ascontiguousarray(coords[..., k]) for k in (0, 1))
    gradient = cv2.remap(_source_gradient(image), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    tears = np.zeros(valid.shape, bool)
    for head, tail, axis in (((slice(None, -1), slice(None)), (slice(1, None), slice(None)), 0),
                             ((slice(None), slice(None, -1)), (slice(None), slice(1, None)), 1)):
        excess = np.diff(coords, axis=axis) - np.diff(base_coords, axis=axis)
        padded = np.pad(excess, [(1, 1) if a == axis else (0, 0) for a in range(2)] + [(0, 0)], mode='edge')
        before, after = (padded[(slice(None, -2), slice(None)) if axis == 0 else (slice(None), slice(None, -2))],
                         padded[(slice(2, None), slice(None)) if axis == 0 else (slice(None), slice(2, None))])
        spike = excess - 0.5 * (before + after)
        jump = (np.hypot(spike[..., 0], spike[..., 1]) > jump_px) & (np.hypot(excess[..., 0], excess[..., 1]) > jump_px)
        flat = np.maximum(gradient[head], gradient[tail]) < edge_grey_per_px
        tears[head] |= jump & valid[head] & valid[tail] & flat
    return tears, valid


def tear_share(layers: Sequence[Layer], images: Sequence[np.ndarray], bank: ProjectionBank,
               half_width_px: float = 72.0, max_elevation_deg: float = 60.0) -> float:
    """Share of the valid band pixels of both cameras of every overlap that are tear pixels."""
    width = bank.grid.width
    rows = band_rows(bank.grid, max_elevation_deg)
    torn = seen = 0
    for overlap in bank.overlaps:
        columns = band_columns(overlap.centre_column, scaled_px(half_width_px, width), width)
        for camera in (overlap.left, overlap.right):
            tears, valid = layer_tears(layers[camera], bank.base(camera), images[camera], rows, columns)
            torn, seen = torn + int(tears.sum()), seen + int(valid.sum())
    return torn / seen if seen else float('nan')
