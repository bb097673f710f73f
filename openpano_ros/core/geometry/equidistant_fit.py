"""Kannala-Brandt (`equidistant`, OpenCV fisheye) approximation of any camera model.

ROS CameraInfo and image_geometry know plumb_bob, rational_polynomial and equidistant only, so
omni (Mei), ds and eucm cameras are published with a fitted equidistant model:
    u = fx theta_d cos(psi) + cx,  v = fy theta_d sin(psi) + cy,
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
theta the angle of a ray from the optical axis and psi its direction around it. The samples are
the pixels of a grid over the image that the true model sees (its field of view); the fit
minimizes the pixel error, first in the least-squares sense and then towards the smallest
maximum (Lawson's iteratively reweighted least squares), and reports max and RMS pixel error.
The exact Kalibr model stays in the camchain; the stitcher always uses that one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openpano_ros.core.geometry.camera_models import CameraModel

SAMPLES_PER_SIDE = 96
_GAUSS_NEWTON_STEPS = 8
_LAWSON_STEPS = 20


@dataclass(frozen=True)
class EquidistantFit:
    """Fitted fx, fy, cx, cy, k1..k4, the field it covers and its pixel error there."""

    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float]
    max_angle_deg: float  # largest angle from the optical axis among the samples
    rms_px: float
    max_px: float

    def project(self, rays: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of rays (..., 3) in the fitted model."""
        theta, cos_psi, sin_psi = _polar(rays)
        theta_d = _theta_d(theta, np.asarray(self.k))
        return np.stack([self.fx * theta_d * cos_psi + self.cx, self.fy * theta_d * sin_psi + self.cy], axis=-1)


def _polar(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rays = np.asarray(rays, dtype=np.float64)
    r = np.hypot(rays[..., 0], rays[..., 1])
    theta = np.arctan2(r, rays[..., 2])
    safe = np.where(r > 0, r, 1.0)
    return theta, np.where(r > 0, rays[..., 0] / safe, 1.0), np.where(r > 0, rays[..., 1] / safe, 0.0)


def _theta_d(theta: np.ndarray, k: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _residuals(params: np.ndarray, theta, cos_psi, sin_psi, uv) -> np.ndarray:
    fx, fy, cx, cy, *k = params
    theta_d = _theta_d(theta, np.asarray(k))
    return np.concatenate([fx * theta_d * cos_psi + cx - uv[:, 0], fy * theta_d * sin_psi + cy - uv[:, 1]])


def _jacobian(params: np.ndarray, theta, cos_psi, sin_psi) -> np.ndarray:
    fx, fy, _, _, *k = params
    theta_d = _theta_d(theta, np.asarray(k))
    powers = np.stack([theta ** (2 * i + 3) for i in range(4)], axis=-1)
    n = theta.size
    ju = np.column_stack([theta_d * cos_psi, np.zeros(n), np.ones(n), np.zeros(n), fx * cos_psi[:, None] * powers])
    jv = np.column_stack([np.zeros(n), theta_d * sin_psi, np.zeros(n), np.ones(n), fy * sin_psi[:, None] * powers])
    return np.vstack([ju, jv])


def _gauss_newton(params, theta, cos_psi, sin_psi, uv, weights, steps: int) -> np.ndarray:
    w = np.sqrt(np.concatenate([weights, weights]))
    for _ in range(steps):
        jac = _jacobian(params, theta, cos_psi, sin_psi) * w[:, None]
        res = _residuals(params, theta, cos_psi, sin_psi, uv) * w
        scale = np.maximum(np.linalg.norm(jac, axis=0), 1e-300)  # columns to unit norm: a well-posed 8x8 system
        jac /= scale
        params = params - np.linalg.solve(jac.T @ jac, jac.T @ res) / scale
    return params


def _errors(params, theta, cos_psi, sin_psi, uv) -> np.ndarray:
    res = _residuals(params, theta, cos_psi, sin_psi, uv)
    return np.hypot(res[:theta.size], res[theta.size:])


def sample_field(model: CameraModel, per_side: int = SAMPLES_PER_SIDE, offset: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of a grid over the image that the model sees, and their unit rays (N, 3)."""
    step = max(model.width, model.height) / per_side
    u, v = np.meshgrid(np.arange(offset * step, model.width, step), np.arange(offset * step, model.height, step))
    uv = np.stack([u.ravel(), v.ravel()], axis=-1) - 0.5 + step / 2
    rays, valid = model.unproject(uv)
    return uv[valid], rays[valid]


def fit_equidistant(model: CameraModel) -> EquidistantFit:
    """The equidistant model closest to `model` in pixels over its field of view in the image."""
    uv, rays = sample_field(model)
    if len(uv) < 16:
        raise ValueError(f'{model.kalibr_model}: too few image pixels in the field of view to fit a model')
    theta, cos_psi, sin_psi = _polar(rays)
    # linear start: the model's fu, fv, cu, cv, then theta_d scale and k1..k4 by least squares
    basis = np.stack([theta ** (2 * i + 1) for i in range(5)], axis=-1)
    design = np.vstack([model.fu * cos_psi[:, None] * basis, model.fv * sin_psi[:, None] * basis])
    target = np.concatenate([uv[:, 0] - model.cu, uv[:, 1] - model.cv])
    c = np.linalg.lstsq(design, target, rcond=None)[0]
    params = np.array([model.fu * c[0], model.fv * c[0], model.cu, model.cv, *(c[1:] / c[0])])
    weights = np.ones(len(uv))
    params = _gauss_newton(params, theta, cos_psi, sin_psi, uv, weights, _GAUSS_NEWTON_STEPS)
    best, best_max = params, _errors(params, theta, cos_psi, sin_psi, uv).max()
    for _ in range(_LAWSON_STEPS):
        errors = _errors(params, theta, cos_psi, sin_psi, uv)
        weights = weights * np.maximum(errors, 1e-12)
        weights /= weights.sum()
        params = _gauss_newton(params, theta, cos_psi, sin_psi, uv, weights, 2)
        worst = _errors(params, theta, cos_psi, sin_psi, uv).max()
        if worst < best_max:
            best, best_max = params, worst
    errors = _errors(best, theta, cos_psi, sin_psi, uv)
    fx, fy, cx, cy, k1, k2, k3, k4 = (float(p) for p in best)
    return EquidistantFit(fx, fy, cx, cy, (k1, k2, k3, k4), float(np.degrees(theta.max())),
                          float(np.sqrt(np.mean(errors ** 2))), float(errors.max()))
