"""Overlap bands: the 30 m base warp with the selected radius (and an optional mesh flow) inside
a half-band around each overlap centre, joined by a raised-cosine transition.

Band sizes are the paper's pixels at W = 1280 (half-band 72 px, transition 12 px) and scale
with the ERP width. Composition works on the remap tables, so the per-group cost stays one
remap per camera whatever the radii.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import band_columns, scaled_px, wrapped_column_delta
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, Layer, ProjectionBank


@dataclass(frozen=True)
class BandParams:
    half_width_px: float = 72.0
    transition_px: float = 12.0


def band_profile(columns: np.ndarray, centre_column: float, width: int, params: BandParams) -> np.ndarray:
    """Weight of the band warp per column: 1 inside, raised-cosine to 0 over the outer transition."""
    half = scaled_px(params.half_width_px, width)
    ramp = scaled_px(params.transition_px, width)
    distance = np.abs(wrapped_column_delta(columns, centre_column, width))
    t = np.clip((distance - (half - ramp)) / ramp, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * t))


def _float_maps(layer: Layer, columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.convertMaps(np.ascontiguousarray(layer.map1[:, columns]),
                           np.ascontiguousarray(layer.map2[:, columns]), cv2.CV_32FC1)


def _flow_grid(flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sampling positions x + flow(x) of a band."""
    rows, cols = np.indices(flow.shape[:2], dtype=np.float32)
    return cols + flow[..., 0].astype(np.float32), rows + flow[..., 1].astype(np.float32)


def _shift(image: np.ndarray, flow: np.ndarray, interpolation: int) -> np.ndarray:
    """image(x + flow(x)) over a band."""
    return cv2.remap(image, *_flow_grid(flow), interpolation, borderMode=cv2.BORDER_REPLICATE)


def compose_layer(bank: ProjectionBank, camera: int, radii: dict[int, float],
                  flows: dict[int, np.ndarray] | None = None, params: BandParams = BandParams()) -> Layer:
    """Camera `camera`'s warp with overlap p using radius radii[p] inside its band.

    `flows[p]` (optional, (H, band width, 2) ERP pixels over `band_columns` of overlap p) moves
    the *right* camera of that overlap inside the band (the gated local mesh).
    """
    base = bank.base(camera)
    width = bank.grid.width
    map1, map2, valid, weight = base.map1.copy(), base.map2.copy(), base.valid.copy(), base.weight.copy()
    for overlap in bank.overlaps:
        if camera not in (overlap.left, overlap.right):
            continue
        radius = radii.get(overlap.index, BASE_RADIUS_M)
        flow = (flows or {}).get(overlap.index) if camera == overlap.right else None
        if radius == BASE_RADIUS_M and flow is None:
            continue
        columns = band_columns(overlap.centre_column, scaled_px(params.half_width_px, width), width)
        beta = band_profile(columns, overlap.centre_column, width, params).astype(np.float32)[None, :]
        target = bank.layer(camera, radius)
        bx, by = _float_maps(base, columns)
        tx, ty = _float_maps(target, columns)
        target_valid = target.valid[:, columns]
        if flow is not None:
            # the warp I(map(x + flow(x))): sample the maps themselves at the shifted positions
            tx, ty = _shift(tx, flow, cv2.INTER_LINEAR), _shift(ty, flow, cv2.INTER_LINEAR)
            target_valid = _shift(target_valid.astype(np.uint8), flow, cv2.INTER_NEAREST) > 0
        mx, my = beta * tx + (1 - beta) * bx, beta * ty + (1 - beta) * by
        band_valid = np.where(beta >= 1, target_valid, target_valid & base.valid[:, columns])
        band_valid |= (beta <= 0) & base.valid[:, columns]
        mx[~band_valid] = -10.0
        my[~band_valid] = -10.0
        fixed1, fixed2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        map1[:, columns], map2[:, columns] = fixed1, fixed2
        valid[:, columns] = band_valid
        weight[:, columns] = np.where(band_valid, np.maximum(weight[:, columns], 1e-3), 0.0)
    return Layer(map1, map2, valid, weight)

