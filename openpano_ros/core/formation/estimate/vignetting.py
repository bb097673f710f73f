"""Vignetting: each camera's radial fall-off, estimated jointly with the exposure log gains from the
overlaps of neighbouring cameras.

Model: camera i delivers g_i V_i(t) s_i^-1 radiance, t the angle from the optical axis over half the
field of view, log V_i(t) = sum_k c_ik t^(2k) (k = 1..degree, so V_i(0) = 1). For an ERP pixel two
neighbours both see (the whole overlap of their 30 m layers, where t_a and t_b differ and the fall-off
is observable, not only the seam band where t_a ~ t_b),
    log(s_a I_a) - log(s_b I_b) = log g_a - log g_b + log V_a(t_a) - log V_b(t_b).
Robustness: dark and saturated pixels are left out; the pixels of an overlap are binned by (t_a, t_b)
and each bin's per-channel median difference (robust to parallax at the 30 m layer and to noise) is
one equation; iteratively reweighted least squares (Cauchy loss) over the bins. The fall-off is one
curve for all channels (lens fall-off is achromatic to first order), the gains are per channel.

Per-camera with shrinkage: c_i = c + d_i, the shared lens curve c free and each camera's deviation d_i
pulled towards zero. A rig's lenses are nominally one model, so the shared curve takes most of the
evidence (each camera is seen by two overlaps only, over part of its field of view), while a camera
whose lens or aperture differs still gets its own curve where the data demand it.

A camera with a flat field (the camchain's `vignetting` key, core.geometry.flat_field) has a known
fall-off: its samples are divided by it, its curve is not estimated (the flat field's own
least-squares curve is reported for it) and pulls the shared curve like a camera's deviation; so the
gains are fitted with the fall-off that is applied.

The sample pixels and their angles are precomputed once per bank (geometry only); a job samples only
those pixels (a 1-row remap) and solves a small system: its CPU stays a few ms.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import angles_to_rays
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, Layer, ProjectionBank
from openpano_ros.core.geometry.rig import Camera

LOG_LUT = np.log(np.maximum(np.arange(256), 1)).astype(np.float32)


@dataclass(frozen=True)
class VignettingParams:
    degree: int = 2  # even powers t^2 .. t^(2 degree)
    samples: int = 4000  # sample pixels per overlap (a regular subgrid of the overlap)
    bin_width: float = 0.1  # of t, in both t_a and t_b
    min_bin_pixels: int = 6
    min_bins: int = 12  # per camera (over its overlaps), else not observable
    min_t_span: float = 0.3  # per camera: the spread of t its bins cover, else not observable
    spread_floor: float = 0.02  # added to a bin's interquartile range (log units) in its weight
    dark: int = 16  # log noise of darker pixels would dominate
    saturated: int = 247
    shrinkage: float = 3.0  # weight of the pull of a camera's curve towards the shared one
    loss_scale: float = 0.02  # Cauchy scale of a bin's residual (log units)
    iterations: int = 4
    edge_range: tuple[float, float] = (0.2, 1.2)  # plausible V(1), else the estimate is refused


@dataclass(frozen=True)
class OverlapSamples:
    """An overlap's sample pixels, ordered by their (t_a, t_b) bin: both cameras' 1-row remap tables,
    the bin of each sample and the powers t^(2k) of both cameras' angles."""

    left: int
    right: int
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]  # (map1, map2) per camera
    key: np.ndarray  # (N,) int64 bin index, non-decreasing
    powers: np.ndarray  # (2, N, degree) float64: t_a^(2k), t_b^(2k)


@dataclass(frozen=True)
class VignettingFit:
    log_gains: np.ndarray  # (n_cameras, 3), zero mean per channel
    coefficients: np.ndarray  # (n_cameras, degree): log V_i(t) = sum_k c_ik t^(2k)


def falloff(coefficients: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """V(t) for coefficients (..., degree): shape coefficients.shape[:-1] + t's shape."""
    powers = (np.asarray(t, np.float64)[..., None] ** 2) ** np.arange(1, coefficients.shape[-1] + 1)
    return np.exp(np.tensordot(coefficients, powers, axes=([-1], [-1])))


def camera_angles(bank: ProjectionBank, index: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """t (angle from the optical axis / half field of view) of ERP pixels seen by camera `index`
    at the base radius."""
    camera = bank.rig.cameras[index]
    rays = angles_to_rays(*bank.grid.angles(cols.astype(np.float64), rows.astype(np.float64))) * BASE_RADIUS_M
    points = rays @ camera.T_cam_body[:3, :3].T + camera.T_cam_body[:3, 3]
    cos_angle = points[:, 2] / np.linalg.norm(points, axis=1)
    return (np.arccos(np.clip(cos_angle, -1, 1)) / np.radians(camera.model.fov_deg / 2)).astype(np.float32)


def pixel_angles(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """t of every calibration pixel (float64, 0 outside the model) and its validity."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    rays, valid = camera.model.unproject(np.stack([u, v], axis=-1))
    t = np.where(valid, np.arccos(np.clip(rays[..., 2], -1, 1)) / np.radians(camera.model.fov_deg / 2), 0)
    return t, valid


def delivered(camera: Camera, image: np.ndarray) -> np.ndarray:
    """A calibration-pixel image in the orientation the layers' tables read (turned when upside down)."""
    return np.ascontiguousarray(image[::-1, ::-1]) if camera.upside_down else image


def flat_field_curve(camera: Camera, degree: int) -> np.ndarray:
    """Least-squares coefficients of log V = sum_k c_k t^(2k) over the flat field's pixels inside the
    field of view (t <= 1, V > 0)."""
    assert camera.flat_field is not None
    t, valid = pixel_angles(camera)
    falloff_image = camera.flat_field.falloff
    use = valid & (t <= 1) & (falloff_image > 0)
    powers = (t[use] ** 2)[:, None] ** np.arange(1, degree + 1)
    return np.linalg.lstsq(powers, np.log(falloff_image[use]), rcond=None)[0]


def flat_field_edge(camera: Camera) -> float:
    """V(1) of the flat field's curve (`flat_field_curve`): what vignetting_edge_cam<i> reports for it."""
    return float(falloff(flat_field_curve(camera, VignettingParams.degree), 1.0))


def _row_tables(layer: Layer, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The layer's remap tables at these ERP pixels, as one row."""
    return np.ascontiguousarray(layer.map1[rows, cols][None]), np.ascontiguousarray(layer.map2[rows, cols][None])


def overlap_samples(bank: ProjectionBank, params: VignettingParams) -> list[OverlapSamples]:
    """Per overlap, a regular subgrid of the pixels both 30 m layers see."""
    out = []
    for overlap in bank.overlaps:
        layers = bank.base(overlap.left), bank.base(overlap.right)
        both = layers[0].valid & layers[1].valid
        step = max(1, int(np.sqrt(both.sum() / params.samples)))
        sub = np.zeros_like(both)
        sub[::step, ::step] = both[::step, ::step]
        rows, cols = np.nonzero(sub)
        t = np.stack([camera_angles(bank, i, rows, cols) for i in (overlap.left, overlap.right)]).astype(np.float64)
        bins = (t / params.bin_width).astype(np.int64)
        key = bins[0] * (int(bins.max()) + 1) + bins[1]
        order = np.argsort(key, kind='stable')
        rows, cols, t, key = rows[order], cols[order], t[:, order], key[order]
        maps = (_row_tables(layers[0], rows, cols), _row_tables(layers[1], rows, cols))
        powers = (t ** 2)[..., None] ** np.arange(1, params.degree + 1)
        out.append(OverlapSamples(overlap.left, overlap.right, maps, key, powers))
    return out


def _sample(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    values = cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)[0]
    return np.repeat(values[:, None], 3, axis=1) if values.ndim == 1 else values


def _bins(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and counts of the runs of equal values of a sorted key."""
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    return starts, np.diff(np.r_[starts, len(key)])


def _run_medians(key: np.ndarray, values: np.ndarray, starts: np.ndarray, counts: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per-column medians and interquartile ranges of `values` (N, C; |values| < 8) over the runs
    (starts, counts) of a sorted key."""
    ranked = np.sort(key[:, None] * 16.0 + np.clip(values, -7.9, 7.9), axis=0) - key[:, None] * 16.0
    at = lambda q: ranked[starts + (q * (counts - 1)).astype(int)]  # noqa: E731  # one sort orders every run
    return 0.5 * (ranked[starts + (counts - 1) // 2] + ranked[starts + counts // 2]), at(0.75) - at(0.25)


class VignettingEstimator:
    """Joint per-camera fall-off and log gains from one group (`estimate`)."""

    def __init__(self, bank: ProjectionBank, static_gains: np.ndarray, params: VignettingParams = VignettingParams()
                 ) -> None:
        self.params = params
        self.n_cameras = len(bank.rig)
        self.log_static = np.log(np.broadcast_to(np.asarray(static_gains, np.float64), (self.n_cameras, 3)))
        self.samples = overlap_samples(bank, params)
        cameras = bank.rig.cameras
        self.known = np.array([c.flat_field is not None for c in cameras])
        self.flat_curves = {i: flat_field_curve(c, params.degree) for i, c in enumerate(cameras) if self.known[i]}
        log_flats = [None if c.flat_field is None else
                     delivered(c, np.log(np.maximum(c.flat_field.falloff, 1e-3)).astype(np.float32)) for c in cameras]
        # per overlap, both cameras' known log V at the samples (0 without a flat field)
        self.known_log = [tuple(np.zeros(len(s.key), np.float32) if (log_flat := log_flats[cam]) is None
                                else cv2.remap(log_flat, *maps, cv2.INTER_LINEAR)[0]
                                for cam, maps in zip((s.left, s.right), s.maps)) for s in self.samples]

    def _equations(self, images: Sequence[np.ndarray]) -> list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray,
                                                                     np.ndarray]]:
        """Per overlap: cameras, per-bin mean powers of t_a and t_b (bins, degree),
        precisions and medians (bins, 3)."""
        p = self.params
        low, high = (p.dark + 1,) * 3, (p.saturated - 1,) * 3
        out = []
        for s, (known_a, known_b) in zip(self.samples, self.known_log):
            a, b = _sample(images[s.left], s.maps[0]), _sample(images[s.right], s.maps[1])
            usable = np.flatnonzero((cv2.inRange(a[:, None], low, high) > 0) & (cv2.inRange(b[:, None], low, high) > 0))
            if not len(usable):
                continue
            key = s.key[usable]  # still sorted
            diff = LOG_LUT[a[usable]] - LOG_LUT[b[usable]] + (self.log_static[s.left] - self.log_static[s.right])
            if self.known[s.left] or self.known[s.right]:
                diff -= (known_a[usable] - known_b[usable])[:, None]
            starts, counts = _bins(key)
            keep = counts >= p.min_bin_pixels
            if not keep.any():
                continue
            medians, spread = _run_medians(key, diff, starts[keep], counts[keep])
            mean_a, mean_b = (np.add.reduceat(s.powers[c, usable], starts, axis=0)[keep] / counts[keep, None]
                              * (not self.known[cam]) for c, cam in ((0, s.left), (1, s.right)))
            # a bin's weight: its median's precision, from its count and spread (parallax widens it)
            precision = counts[keep, None] / (spread ** 2 + p.spread_floor ** 2)
            out.append((s.left, s.right, mean_a, mean_b, precision, medians))
        return out

    def estimate(self, images: Sequence[np.ndarray]) -> VignettingFit | None:
        """Log gains and fall-off coefficients of one group (None when the fall-off is not observable)."""
        p, n, k = self.params, self.n_cameras, self.params.degree
        equations = self._equations(images)
        bins, spans = np.zeros(n, int), [[] for _ in range(n)]
        for left, right, mean_a, mean_b, _, _ in equations:
            for cam, mean in ((left, mean_a), (right, mean_b)):
                bins[cam] += len(mean)
                spans[cam].extend(np.sqrt(mean[:, 0]))
        estimated = ~self.known
        if np.any(bins[estimated] < p.min_bins) or any(np.ptp(spans[i]) < p.min_t_span
                                                       for i in np.flatnonzero(estimated)):
            return None
        # unknowns per channel: log gains (n), then shared curve (k) and deviations (n k), common to channels
        n_unknowns = 3 * n + k + n * k
        rows, rhs, weights = [], [], []
        for left, right, mean_a, mean_b, precision, medians in equations:
            for ch in range(3):
                block = np.zeros((len(medians), n_unknowns))
                block[:, ch * n + left] += 1.0
                block[:, ch * n + right] -= 1.0
                block[:, 3 * n:3 * n + k] += mean_a - mean_b
                block[:, 3 * n + k + left * k:3 * n + k + (left + 1) * k] += mean_a
                block[:, 3 * n + k + right * k:3 * n + k + (right + 1) * k] -= mean_b
                rows.append(block)
                rhs.append(medians[:, ch])
                weights.append(np.sqrt(precision[:, ch]))
        system, target, base_weight = np.vstack(rows), np.concatenate(rhs), np.concatenate(weights)
        scale = float(np.sqrt(np.mean(base_weight ** 2) * len(base_weight) / (n * k * 3)))
        constraints = np.zeros((3 + n * k, n_unknowns))
        for ch in range(3):
            constraints[ch, ch * n:(ch + 1) * n] = 1.0  # zero mean log gain per channel
        constraints[3:, 3 * n + k:] = np.eye(n * k) * p.shrinkage
        # a flat field's curve pulls the shared one as a camera's deviation does (the lenses are one model)
        pulls = [np.eye(k, n_unknowns, 3 * n) * p.shrinkage for _ in self.flat_curves]
        constraints = np.vstack([constraints, *pulls])
        pulled_to = np.concatenate([np.zeros(3 + n * k), *(c * p.shrinkage for c in self.flat_curves.values())])
        robust = np.ones_like(base_weight)
        prior, prior_rhs = constraints.T @ constraints * scale ** 2, constraints.T @ pulled_to * scale ** 2
        for _ in range(p.iterations):
            w2 = (base_weight * robust) ** 2
            normal = system.T @ (system * w2[:, None]) + prior  # normal equations: the system is small
            solution, _, rank, _ = np.linalg.lstsq(normal, system.T @ (target * w2) + prior_rhs, rcond=None)
            if rank < n_unknowns:
                return None
            residual = system @ solution - target
            robust = 1.0 / np.sqrt(1.0 + (residual / p.loss_scale) ** 2)
        log_gains = solution[:3 * n].reshape(3, n).T
        coefficients = solution[3 * n:3 * n + k] + solution[3 * n + k:].reshape(n, k)
        edge = falloff(coefficients, 1.0)[estimated]
        if not np.all((edge >= p.edge_range[0]) & (edge <= p.edge_range[1])):
            return None
        for i, curve in self.flat_curves.items():
            coefficients[i] = curve
        return VignettingFit(log_gains, coefficients)


class FalloffState:
    """The accepted joint fit: moving averages of the fall-off coefficients and of the log gains
    estimated with them (the first estimate taken as is), like the exposure's log gains."""

    def __init__(self, smoothing: float) -> None:
        self.smoothing = smoothing
        self.coefficients: np.ndarray | None = None
        self.log_gains: np.ndarray | None = None

    def update(self, fit: VignettingFit | None) -> None:
        if fit is None:
            return
        if self.coefficients is None or self.log_gains is None:
            self.coefficients, self.log_gains = np.array(fit.coefficients), np.array(fit.log_gains)
        else:
            alpha = self.smoothing
            self.coefficients = (1 - alpha) * self.coefficients + alpha * fit.coefficients
            self.log_gains = (1 - alpha) * self.log_gains + alpha * fit.log_gains

    @property
    def edge(self) -> list[float]:
        """V(1) per camera: brightness at the edge of the field of view ([] before an estimate)."""
        return [] if self.coefficients is None else falloff(self.coefficients, 1.0).tolist()
