"""Tears: a measure of formation defects that needs no ground truth.

A layer tears where its composed remap jumps in the source image between two neighbouring
output pixels while the source image has no edge there: the ERP then shows a piece of the image
pasted beside one from elsewhere (a wall's stripe on the floor, a broken line) although nothing
in the camera's view ends there. A real occlusion edge also makes the remap jump, but where the
occluder ends the source image has an edge, so it is not counted.

Per overlap band (the fixed bands of the other metrics: 72 px half-band at W = 1280, elevations
within +-60 degrees) and per camera of the pair, the rule of core.formation.tear_rule (the one the depth
estimate's tear guard applies) on the layer's source coordinates less the 30 m base layer's: a pixel
tears where the step to its right (lower) neighbour exceeds `jump_px` source pixels and differs by
as much from the mean of the steps beside it (a step, not a ramp: the raised-cosine transition of a
radius band spreads its shift over several pixels and does not tear) and the source image's
gradient magnitude, sampled through the layer at both pixels, stays below `edge_grey_per_px`.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.radius import gray
from openpano_ros.core.formation.tear_rule import TEAR_EDGE_GREY, TEAR_JUMP_PX, image_gradient, step_pixels
from openpano_ros.core.geometry.erp import band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import Layer, ProjectionBank
from openpano_ros.evaluation.metrics.alignment import band_rows


def source_coordinates(layer: Layer, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(len(rows), len(columns), 2) float32 source pixel coordinates of a layer's remap."""
    map1, map2 = layer.map1[np.ix_(rows, columns)], layer.map2[np.ix_(rows, columns)]
    x, y = cv2.convertMaps(np.ascontiguousarray(map1), np.ascontiguousarray(map2), cv2.CV_32FC1)
    return np.stack([x, y], axis=-1)


def layer_tears(layer: Layer, base: Layer, image: np.ndarray, rows: np.ndarray, columns: np.ndarray,
                jump_px: float = TEAR_JUMP_PX, edge_grey_per_px: float = TEAR_EDGE_GREY
                ) -> tuple[np.ndarray, np.ndarray]:
    """Tear pixels (bool) of one layer over the band `rows` x `columns` (in ERP order, so a
    wrapped band's columns are neighbours), and where the layer is valid there."""
    coords = source_coordinates(layer, rows, columns)
    x, y = (np.ascontiguousarray(coords[..., k]) for k in (0, 1))
    gradient = cv2.remap(image_gradient(gray(image)), x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    valid = layer.valid[np.ix_(rows, columns)]
    excess = coords - source_coordinates(base, rows, columns)
    tears = step_pixels(np.ascontiguousarray(excess[..., 0]), np.ascontiguousarray(excess[..., 1]),
                        valid & (gradient < edge_grey_per_px), jump_px, False)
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
