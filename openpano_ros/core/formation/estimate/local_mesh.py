"""Gated local mesh for one overlap (paper Sec. IV-B, "Gated local mesh").

Controls are mutual matches at the selected radius: ERP positions p_L (left camera's layer) and
p_R (right camera's layer) of the same scene point; the residual is d = p_R - p_L (column part
wrapped). The mesh is

1. triggered only with >= `min_controls` controls in the band whose median |d| exceeds
   `trigger_median_px`;
2. split spatially: controls sorted by ERP row, every third (ranks 2, 5, 8, ...) is held out for
   validation, the rest (about two thirds) are fitted;
3. fitted as distance-weighted local affine maps on a node grid (every `node_step_px` over the
   band, all rows): at each node q, d(p) ~ t + M (p - q) minimizes
       sum_k w_k |t + M (p_k - q) - d_k|^2 + lambda (|t - t0|^2 + |sigma M|^2),
   w_k = exp(-|p_k - q|^2 / (2 sigma^2)), t0 the median fitted residual (the global mean
   translation the map falls back to where few controls are near);
4. interpolated bilinearly from the nodes to a dense flow (H, band width, 2), float32;
5. accepted when the validation median error drops by >= `min_gain_px` and >= `min_gain_frac`
   and the validation P90 rises by <= `max_p90_rise_frac`.

Flow convention (backward map, ready for cv2.remap): flow[y, x] = predicted p_R - p_L at left-
layer position (band column x, row y); the corrected right layer is
    R'(x, y) = R(band[x] + flow_x, y + flow_y)          (`apply_flow`)
so the content the right camera shows at p_R moves to p_L. The validation error after the mesh
is |d_k - flow(p_L,k)|.

Pixel thresholds are at 1280 ERP columns (`reference_width`) and scaled with the grid width.
The seam re-run and keep/restore decision belong to the pipeline (`keep_mesh`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import REFERENCE_WIDTH, wrapped_column_delta


@dataclass(frozen=True)
class MeshParams:
    min_controls: int = 15
    trigger_median_px: float = 8.0
    validation_every: int = 3  # every n-th control by ERP row is held out
    node_step_px: float = 24.0
    sigma_px: float = 48.0  # Gaussian distance weight
    regularization: float = 1.0  # lambda, in units of one fully weighted control
    min_gain_px: float = 1.0
    min_gain_frac: float = 0.12
    max_p90_rise_frac: float = 0.02
    keep_tolerance: float = 0.005  # selected-path cost increase allowed with the mesh
    reference_width: int = REFERENCE_WIDTH

    def __post_init__(self) -> None:
        if self.validation_every < 2:
            raise ValueError(f'validation_every must be >= 2, got {self.validation_every}')
        if self.node_step_px <= 0 or self.sigma_px <= 0:
            raise ValueError('node_step_px and sigma_px must be positive')


@dataclass(frozen=True, eq=False)
class MeshResult:
    accepted: bool
    flow: np.ndarray | None  # (H, len(band), 2) float32 when accepted
    band: np.ndarray  # integer ERP columns of the flow, wrapped
    stats: dict = field(default_factory=dict)
    triggered: bool = False
    reason: str = ''


def _bilinear(field_: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample a node field (ny, nx, C) at continuous node coordinates, clamped at the edges."""
    ny, nx = field_.shape[:2]
    x = np.clip(x, 0, nx - 1)
    y = np.clip(y, 0, ny - 1)
    x0 = np.minimum(np.floor(x).astype(int), max(nx - 2, 0))
    y0 = np.minimum(np.floor(y).astype(int), max(ny - 2, 0))
    x1, y1 = np.minimum(x0 + 1, nx - 1), np.minimum(y0 + 1, ny - 1)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    top = field_[y0, x0] * (1 - fx) + field_[y0, x1] * fx
    bottom = field_[y1, x0] * (1 - fx) + field_[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _fit_nodes(nodes: np.ndarray, points: np.ndarray, residuals: np.ndarray, sigma: float,
               regularization: float, prior: np.ndarray) -> np.ndarray:
    """Weighted, regularized local affine fit at each node (N, 2) -> translations (N, 2)."""
    rel = (points[None, :, :] - nodes[:, None, :]) / sigma  # (N, K, 2)
    w = np.exp(-0.5 * (rel ** 2).sum(axis=2))  # (N, K)
    design = np.concatenate([np.ones(rel.shape[:2] + (1,)), rel], axis=2)  # (N, K, 3)
    normal = np.einsum('nk,nki,nkj->nij', w, design, design) + regularization * np.eye(3)
    rhs = np.einsum('nk,nki,kc->nic', w, design, residuals)  # (N, 3, 2)
    rhs[:, 0, :] += regularization * prior
    coef = np.linalg.solve(normal, rhs)
    return coef[:, 0, :]


def _stats(errors: np.ndarray) -> tuple[float, float]:
    return float(np.median(errors)), float(np.percentile(errors, 90))


def fit_local_mesh(pos_left: np.ndarray, pos_right: np.ndarray, band: np.ndarray, height: int,
                   width: int, params: MeshParams = MeshParams()) -> MeshResult:
    """Gate, fit and validate the mesh of one overlap from control ERP positions (K, 2) each.

    `band` are the overlap band's ERP columns (contiguous modulo `width`, e.g.
    `erp.band_columns`); `height`, `width` the ERP size.
    """
    band = np.asarray(band, dtype=int)
    scale = width / params.reference_width
    pos_left = np.asarray(pos_left, dtype=np.float64).reshape(-1, 2)
    pos_right = np.asarray(pos_right, dtype=np.float64).reshape(-1, 2)
    residual = np.stack([wrapped_column_delta(pos_right[:, 0], pos_left[:, 0], width),
                         pos_right[:, 1] - pos_left[:, 1]], axis=1)
    local_x = wrapped_column_delta(pos_left[:, 0], band[0], width)
    inside = (local_x >= 0) & (local_x <= len(band) - 1) & np.isfinite(residual).all(axis=1)
    local = np.stack([local_x, pos_left[:, 1]], axis=1)[inside]
    residual = residual[inside]
    magnitude = np.hypot(residual[:, 0], residual[:, 1])
    stats: dict = {'n_controls': int(len(residual))}
    if len(residual) < params.min_controls:
        return MeshResult(False, None, band, stats, False, f'{len(residual)} controls < {params.min_controls}')
    median = float(np.median(magnitude))
    stats['median_px'] = median
    if median <= params.trigger_median_px * scale:
        return MeshResult(False, None, band, stats, False,
                          f'median displacement {median:.2f} px <= {params.trigger_median_px * scale:.2f} px')

    order = np.argsort(local[:, 1], kind='stable')
    is_val = np.zeros(len(order), bool)
    is_val[order[params.validation_every - 1::params.validation_every]] = True
    fit_pts, fit_res = local[~is_val], residual[~is_val]
    val_pts, val_res = local[is_val], residual[is_val]

    step = params.node_step_px * scale
    nx = max(2, int(np.ceil((len(band) - 1) / step)) + 1)
    ny = max(2, int(np.ceil((height - 1) / step)) + 1)
    xs, ys = np.linspace(0, len(band) - 1, nx), np.linspace(0, height - 1, ny)
    nodes = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    prior = np.median(fit_res, axis=0)
    node_flow = _fit_nodes(nodes, fit_pts, fit_res, params.sigma_px * scale, params.regularization,
                           prior).reshape(ny, nx, 2)

    def node_coords(points):
        return points[:, 0] * (nx - 1) / (len(band) - 1), points[:, 1] * (ny - 1) / (height - 1)

    before = np.hypot(val_res[:, 0], val_res[:, 1])
    after_vec = val_res - _bilinear(node_flow, *node_coords(val_pts))
    after = np.hypot(after_vec[:, 0], after_vec[:, 1])
    b_med, b_p90 = _stats(before)
    a_med, a_p90 = _stats(after)
    stats.update(before_median=b_med, after_median=a_med, before_p90=b_p90, after_p90=a_p90,
                 n_fit=int(len(fit_res)), n_val=int(len(val_res)))
    gain = b_med - a_med
    accepted = (gain >= params.min_gain_px * scale and gain >= params.min_gain_frac * b_med
                and a_p90 <= b_p90 * (1.0 + params.max_p90_rise_frac))
    if not accepted:
        return MeshResult(False, None, band, stats, True,
                          f'validation median {b_med:.2f} -> {a_med:.2f} px, P90 {b_p90:.2f} -> {a_p90:.2f} px')
    gx, gy = np.meshgrid(np.arange(len(band), dtype=np.float64), np.arange(height, dtype=np.float64))
    flow = _bilinear(node_flow, gx * (nx - 1) / (len(band) - 1), gy * (ny - 1) / (height - 1))
    return MeshResult(True, flow.astype(np.float32), band, stats, True, 'accepted')


def fit_overlap_mesh(matches, radius: float, band: np.ndarray, height: int, width: int,
                     params: MeshParams = MeshParams()) -> MeshResult:
    """`fit_local_mesh` on the inlier controls of a `radius_selection.MatchSet` at `radius`."""
    pos_left, pos_right = matches.controls(radius)
    return fit_local_mesh(pos_left, pos_right, band, height, width, params)


def apply_flow(layer: np.ndarray, flow: np.ndarray, band: np.ndarray,
               interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Copy of an ERP image (H, W[, C]) with the band columns resampled by the backward flow.

    Sampling wraps horizontally (columns) and clamps vertically; use INTER_NEAREST for masks.
    """
    band = np.asarray(band, dtype=int)
    height, width = layer.shape[:2]
    if flow.shape != (height, len(band), 2):
        raise ValueError(f'flow must have shape {(height, len(band), 2)}, got {flow.shape}')
    map_x = np.mod(band[None, :] + flow[..., 0].astype(np.float64), width).astype(np.float32)
    map_y = np.clip(np.arange(height)[:, None] + flow[..., 1], 0, height - 1).astype(np.float32)
    src = layer.view(np.uint8) if layer.dtype == bool else layer
    warped = cv2.remap(src, map_x, map_y, interpolation, borderMode=cv2.BORDER_WRAP)
    out = layer.copy()
    out[:, band] = warped.astype(bool) if layer.dtype == bool else warped
    return out


def keep_mesh(cost_with: float, cost_without: float, tolerance: float = 0.005) -> bool:
    """Keep the mesh when the selected-path seam cost is at most `tolerance` higher with it."""
    return float(cost_with) <= float(cost_without) + tolerance
