"""Central camera models of Kalibr, vectorized, with validity masks.

Conventions: points and rays are in the camera optical frame (x right, y down, z forward);
pixel (0, 0) is the centre of the top-left pixel (Kalibr and OpenCV convention). Every model
limits its field of view to `fov_deg` (full angle about the optical axis, default 200 degrees).

Supported Kalibr models (camera_model / distortion_model):
- pinhole / equidistant: Kannala-Brandt k1..k4 (OpenCV fisheye model), intrinsics [fu, fv, cu, cv]
- pinhole / radtan or none: perspective with radial-tangential k1, k2, p1, p2
- omni / radtan or none: Mei unified model, intrinsics [xi, fu, fv, cu, cv]
- ds / none: double sphere, intrinsics [xi, alpha, fu, fv, cu, cv]
- eucm / none: extended unified, intrinsics [alpha, beta, fu, fv, cu, cv]

`make_camera_model` checks every value: finite; resolution integers within 16..16384; focal
lengths > 0 and at most `MAX_FOCAL_PER_PIXEL` x the larger image side; the principal point within
one image size around the image; the extra intrinsics and the distortion coefficients within the
bounds of their model (`Limit`).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_FOV_DEG = 200.0
RESOLUTION_RANGE = (16, 16384)
# focal lengths above 100 x the larger image side: a pinhole field of view under 1.2 degrees (a
# telescope, not a panorama camera); the rigs in calib/ and docs/rigs have 0.23..0.6 x
MAX_FOCAL_PER_PIXEL = 100.0
_NEWTON_STEPS = 20


@dataclass(frozen=True)
class Limit:
    """Sane range of one model parameter: low <= value <= high (low < value when `low_open`)."""

    name: str
    low: float
    high: float = math.inf
    low_open: bool = False

    def violation(self, value: float) -> str | None:
        """None when `value` is within range, else what is wrong with it."""
        if (value > self.low if self.low_open else value >= self.low) and value <= self.high:
            return None
        low = f'> {self.low:g}' if self.low_open else f'>= {self.low:g}'
        high = f' and <= {self.high:g}' if self.high < math.inf else ''
        return f'{self.name} must be {low}{high}, got {value:g}'


DISTORTION_LIMITS: dict[str, tuple[Limit, ...]] = {
    'equidistant': tuple(Limit(f'k{i}', -10.0, 10.0) for i in range(1, 5)),
    'radtan': (Limit('k1', -100.0, 100.0), Limit('k2', -100.0, 100.0), Limit('p1', -1.0, 1.0),
               Limit('p2', -1.0, 1.0)),
}


def _check_last_dim(array: np.ndarray, size: int, name: str) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim < 1 or array.shape[-1] != size:
        raise ValueError(f'{name} must have shape (..., {size}), got {array.shape}')
    return array


class CameraModel(ABC):
    """Projection composed with a distortion; subclasses implement the normalized maps."""

    kalibr_model: str = ''
    kalibr_distortion: str = 'none'
    extra_limits: tuple[Limit, ...] = ()  # the intrinsics before fu, fv, cu, cv

    def __init__(self, intrinsics: Sequence[float] | np.ndarray, distortion: Sequence[float] | np.ndarray,
                 resolution: Sequence[int], fov_deg: float = DEFAULT_FOV_DEG) -> None:
        self.intrinsics = np.asarray(intrinsics, dtype=np.float64)
        self.distortion = np.asarray(distortion, dtype=np.float64)
        self.width, self.height = int(resolution[0]), int(resolution[1])
        if not 0.0 < fov_deg <= 360.0:
            raise ValueError(f'fov_deg: must be in (0, 360], got {fov_deg}')
        self.fov_deg = float(fov_deg)
        self._cos_half_fov = np.cos(np.radians(min(fov_deg, 359.999) / 2.0))
        fu, fv, cu, cv = self.intrinsics[-4:]
        self.fu, self.fv, self.cu, self.cv = float(fu), float(fv), float(cu), float(cv)

    @property
    def cos_half_fov(self) -> float:
        """Cosine of half the field of view: points with z < cos_half_fov * |p| are not seen."""
        return float(self._cos_half_fov)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame points (..., 3) to pixels (..., 2) and a validity mask (...)."""
        points = _check_last_dim(points, 3, 'points')
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        norm = np.sqrt(x * x + y * y + z * z)
        with np.errstate(divide='ignore', invalid='ignore'):
            mx, my, valid = self._project_normalized(x, y, z, norm)
            valid &= norm > 0
            valid &= z >= self._cos_half_fov * norm
        u, v = self.fu * mx + self.cu, self.fv * my + self.cv
        valid &= np.isfinite(u) & np.isfinite(v)
        return np.stack([u, v], axis=-1), valid

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lift pixels (..., 2) to unit rays (..., 3) and a validity mask (...)."""
        uv = _check_last_dim(uv, 2, 'uv')
        mx = (uv[..., 0] - self.cu) / self.fu
        my = (uv[..., 1] - self.cv) / self.fv
        with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
            rays, valid = self._unproject_normalized(mx, my)
            norm = np.linalg.norm(rays, axis=-1)
            rays = rays / norm[..., None]
            valid &= np.isfinite(rays).all(axis=-1)
            valid &= rays[..., 2] >= self._cos_half_fov
        rays[~valid] = 0.0
        return rays, valid

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """True where a pixel position lies inside the image (centres-at-integers convention)."""
        u, v = uv[..., 0], uv[..., 1]
        return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    def scaled(self, factor: float) -> CameraModel:
        """The same lens on an image resampled by `factor` (e.g. 0.5 for half resolution)."""
        intr = self.intrinsics.copy()
        intr[-4:-2] *= factor
        intr[-2:] = (intr[-2:] + 0.5) * factor - 0.5
        res = (round(self.width * factor), round(self.height * factor))
        return type(self)(intr, self.distortion, res, self.fov_deg)

    @abstractmethod
    def _project_normalized(self, x, y, z, norm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalized image coordinates (before fu, fv, cu, cv) and model validity."""

    @abstractmethod
    def _unproject_normalized(self, mx, my) -> tuple[np.ndarray, np.ndarray]:
        """Unnormalized rays for normalized coordinates and model validity."""


class _RadTan:
    """Radial-tangential distortion (k1, k2, p1, p2) on normalized coordinates."""

    def __init__(self, coeffs: np.ndarray) -> None:
        self.k1, self.k2, self.p1, self.p2 = (float(c) for c in coeffs)
        # largest r^2 where the radial part r(1 + k1 r^2 + k2 r^4) is still increasing
        roots = np.roots([5 * self.k2, 3 * self.k1, 1]) if self.k2 else (
            np.array([-1 / (3 * self.k1)]) if self.k1 else np.array([]))
        positive = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
        self.max_r2 = min(positive) if positive else np.inf

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r2 = x * x + y * y
        radial = 1 + self.k1 * r2 + self.k2 * r2 * r2
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return xd, yd, r2 < self.max_r2

    def undistort(self, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Newton iterations on the 2x2 Jacobian; starts from the distorted point."""
        x, y = xd.copy(), yd.copy()
        for _ in range(_NEWTON_STEPS):
            r2 = x * x + y * y
            radial = 1 + self.k1 * r2 + self.k2 * r2 * r2
            d_radial = 2 * self.k1 + 4 * self.k2 * r2  # d radial / d(r2) * 2
            fx, fy, _ = self.distort(x, y)
            ex, ey = fx - xd, fy - yd
            j11 = radial + x * x * d_radial + 2 * self.p1 * y + 6 * self.p2 * x
            j12 = x * y * d_radial + 2 * self.p1 * x + 2 * self.p2 * y
            j21 = x * y * d_radial + 2 * self.p1 * x + 2 * self.p2 * y
            j22 = radial + y * y * d_radial + 6 * self.p1 * y + 2 * self.p2 * x
            det = j11 * j22 - j12 * j21
            x = x - (j22 * ex - j12 * ey) / det
            y = y - (-j21 * ex + j11 * ey) / det
        return x, y


class PinholeEquidistant(CameraModel):
    """Kannala-Brandt: theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""

    kalibr_model, kalibr_distortion = 'pinhole', 'equidistant'

    def __init__(self, intrinsics, distortion, resolution, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().__init__(intrinsics, distortion, resolution, fov_deg)
        if self.distortion.shape != (4,):
            raise ValueError(f'distortion_coeffs: equidistant needs 4 values, got {self.distortion.size}')
        thetas = np.linspace(0.0, np.pi, 20001)
        rising = self._d_theta_d(thetas) > 0
        self.max_theta = float(thetas[np.argmin(rising)] if not rising.all() else np.pi)
        self.max_theta_d = float(self._theta_d(np.array(self.max_theta)))

    def _theta_d(self, theta: np.ndarray) -> np.ndarray:
        t2 = theta * theta
        k1, k2, k3, k4 = self.distortion
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _d_theta_d(self, theta: np.ndarray) -> np.ndarray:
        t2 = theta * theta
        k1, k2, k3, k4 = self.distortion
        return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def _project_normalized(self, x, y, z, norm):
        r = np.sqrt(x * x + y * y)
        theta = np.arctan2(r, z)
        scale = np.where(r > 0, self._theta_d(theta) / r, 1.0)
        return x * scale, y * scale, theta < self.max_theta

    def _unproject_normalized(self, mx, my):
        theta_d = np.hypot(mx, my)
        valid = theta_d < self.max_theta_d
        target = np.minimum(theta_d, self.max_theta_d)
        theta = target.copy()
        for _ in range(_NEWTON_STEPS):
            theta = theta - (self._theta_d(theta) - target) / self._d_theta_d(theta)
            theta = np.clip(theta, 0.0, self.max_theta)
        scale = np.where(theta_d > 0, np.sin(theta) / theta_d, 1.0)
        return np.stack([mx * scale, my * scale, np.cos(theta)], axis=-1), valid


class PinholeRadtan(CameraModel):
    """Perspective camera with radial-tangential distortion (front hemisphere only)."""

    kalibr_model, kalibr_distortion = 'pinhole', 'radtan'

    def __init__(self, intrinsics, distortion, resolution, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().__init__(intrinsics, distortion, resolution, fov_deg)
        self._radtan = _RadTan(self.distortion)

    def _project_normalized(self, x, y, z, norm):
        mx, my, valid = self._radtan.distort(x / z, y / z)
        return mx, my, valid & (z > 0)

    def _unproject_normalized(self, mx, my):
        x, y = self._radtan.undistort(mx, my)
        return np.stack([x, y, np.ones_like(x)], axis=-1), x * x + y * y < self._radtan.max_r2


class Omni(CameraModel):
    """Mei unified model: sphere point projected from (0, 0, -xi), then radtan distortion.

    For xi > 1 the projection folds back for directions beyond acos(-1/xi) from the
    optical axis; those are invalid (and for xi <= 1 beyond acos(-xi)).
    """

    kalibr_model, kalibr_distortion = 'omni', 'radtan'
    extra_limits = (Limit('xi', 0.0, 5.0),)

    def __init__(self, intrinsics, distortion, resolution, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().__init__(intrinsics, distortion, resolution, fov_deg)
        self.xi = float(self.intrinsics[0])
        self._radtan = _RadTan(self.distortion)
        self._fold = self.xi if self.xi <= 1 else 1.0 / self.xi

    def _project_normalized(self, x, y, z, norm):
        denom = z + self.xi * norm
        mx, my, valid = self._radtan.distort(x / denom, y / denom)
        return mx, my, valid & (z > -self._fold * norm)

    def _unproject_normalized(self, mx, my):
        x, y = self._radtan.undistort(mx, my)
        r2 = x * x + y * y
        disc = 1 + (1 - self.xi ** 2) * r2
        factor = (self.xi + np.sqrt(np.maximum(disc, 0))) / (1 + r2)
        rays = np.stack([factor * x, factor * y, factor - self.xi], axis=-1)
        valid = (disc >= 0) & (r2 < self._radtan.max_r2) & (rays[..., 2] > -self._fold * factor)
        return rays, valid


class DoubleSphere(CameraModel):
    """Double sphere model (Usenko et al. 2018)."""

    kalibr_model = 'ds'
    extra_limits = (Limit('xi', -1.0, 1.0), Limit('alpha', 0.0, 1.0))

    def __init__(self, intrinsics, distortion, resolution, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().__init__(intrinsics, distortion, resolution, fov_deg)
        self.xi, self.alpha = float(self.intrinsics[0]), float(self.intrinsics[1])
        a = self.alpha
        w1 = a / (1 - a) if a <= 0.5 else (1 - a) / a
        self._w2 = (w1 + self.xi) / np.sqrt(2 * w1 * self.xi + self.xi ** 2 + 1)

    def _project_normalized(self, x, y, z, norm):
        zeta = self.xi * norm + z
        d2 = np.sqrt(x * x + y * y + zeta * zeta)
        denom = self.alpha * d2 + (1 - self.alpha) * zeta
        return x / denom, y / denom, z > -self._w2 * norm

    def _unproject_normalized(self, mx, my):
        a, xi = self.alpha, self.xi
        r2 = mx * mx + my * my
        valid = np.ones_like(r2, dtype=bool) if a <= 0.5 else r2 <= 1 / (2 * a - 1)
        mz = (1 - a * a * r2) / (a * np.sqrt(np.maximum(1 - (2 * a - 1) * r2, 0)) + 1 - a)
        factor = (mz * xi + np.sqrt(np.maximum(mz * mz + (1 - xi * xi) * r2, 0))) / (mz * mz + r2)
        rays = np.stack([factor * mx, factor * my, factor * mz - xi], axis=-1)
        norm = np.linalg.norm(rays, axis=-1)
        return rays, valid & (rays[..., 2] > -self._w2 * norm)


class ExtendedUnified(CameraModel):
    """Extended unified camera model (Khomutenko et al. 2016)."""

    kalibr_model = 'eucm'
    extra_limits = (Limit('alpha', 0.0, 1.0), Limit('beta', 0.0, 10.0, low_open=True))

    def __init__(self, intrinsics, distortion, resolution, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().__init__(intrinsics, distortion, resolution, fov_deg)
        self.alpha, self.beta = float(self.intrinsics[0]), float(self.intrinsics[1])
        a = self.alpha
        self._w = a / (1 - a) if a <= 0.5 else (1 - a) / a

    def _project_normalized(self, x, y, z, norm):
        d = np.sqrt(self.beta * (x * x + y * y) + z * z)
        denom = self.alpha * d + (1 - self.alpha) * z
        return x / denom, y / denom, z > -self._w * d

    def _unproject_normalized(self, mx, my):
        a, b = self.alpha, self.beta
        r2 = mx * mx + my * my
        valid = np.ones_like(r2, dtype=bool) if a <= 0.5 else r2 <= 1 / (b * (2 * a - 1))
        mz = (1 - b * a * a * r2) / (a * np.sqrt(np.maximum(1 - (2 * a - 1) * b * r2, 0)) + 1 - a)
        rays = np.stack([mx, my, mz], axis=-1)
        d = np.sqrt(b * r2 + mz * mz)
        return rays, valid & (mz > -self._w * d)


# (camera_model, distortion_model) -> (class, number of intrinsics, number of distortion coeffs)
MODELS: dict[tuple[str, str], tuple[type[CameraModel], int, int]] = {
    ('pinhole', 'equidistant'): (PinholeEquidistant, 4, 4),
    ('pinhole', 'radtan'): (PinholeRadtan, 4, 4),
    ('pinhole', 'none'): (PinholeRadtan, 4, 0),
    ('omni', 'radtan'): (Omni, 5, 4),
    ('omni', 'none'): (Omni, 5, 0),
    ('ds', 'none'): (DoubleSphere, 6, 0),
    ('eucm', 'none'): (ExtendedUnified, 6, 0),
}


def _check_values(cls: type[CameraModel], distortion_model: str, intrinsics: Sequence[float],
                  coeffs: Sequence[float], resolution: Sequence[float], fov_deg: float) -> None:
    """ValueError 'key[i]: what is wrong' for the first value out of its model's range."""
    for key, values in (('intrinsics', intrinsics), ('distortion_coeffs', coeffs), ('resolution', resolution)):
        for i, value in enumerate(values):
            if not math.isfinite(value):
                raise ValueError(f'{key}[{i}]: must be a finite number, got {value}')
    low, high = RESOLUTION_RANGE
    for i, value in enumerate(resolution):
        if value != int(value) or not low <= value <= high:
            raise ValueError(f'resolution[{i}]: must be an integer within {low}..{high}, got {value:g}')
    if not (math.isfinite(fov_deg) and 0.0 < fov_deg <= 360.0):
        raise ValueError(f'fov_deg: must be in (0, 360], got {fov_deg:g}')
    width, height = resolution
    max_focal = MAX_FOCAL_PER_PIXEL * max(width, height)
    limits = (*cls.extra_limits, Limit('focal length fu', 0.0, max_focal, low_open=True),
              Limit('focal length fv', 0.0, max_focal, low_open=True),
              Limit('principal point cu (within one image width around the image)', -width, 2 * width),
              Limit('principal point cv (within one image height around the image)', -height, 2 * height))
    for i, (limit, value) in enumerate(zip(limits, intrinsics)):
        if (problem := limit.violation(value)) is not None:
            raise ValueError(f'intrinsics[{i}]: {problem}')
    for i, (limit, value) in enumerate(zip(DISTORTION_LIMITS.get(distortion_model, ()), coeffs)):
        if (problem := limit.violation(value)) is not None:
            raise ValueError(f'distortion_coeffs[{i}]: {problem}')


def make_camera_model(camera_model: str, intrinsics: Sequence[float], distortion_model: str,
                      distortion_coeffs: Sequence[float], resolution: Sequence[float],
                      fov_deg: float = DEFAULT_FOV_DEG) -> CameraModel:
    """Build a model from Kalibr camchain fields; raises ValueError 'key: problem' naming the bad field."""
    key = (str(camera_model), str(distortion_model or 'none'))
    if key not in MODELS:
        known = ', '.join(f'{m}/{d}' for m, d in MODELS)
        raise ValueError(f'camera_model: {key[0]} with distortion_model {key[1]} is not supported (known: {known})')
    cls, n_intr, n_dist = MODELS[key]
    if len(intrinsics) != n_intr:
        raise ValueError(f'intrinsics: {key[0]} needs {n_intr} values, got {len(intrinsics)}')
    coeffs = [float(c) for c in distortion_coeffs or []]
    if n_dist == 0 and any(coeffs):
        raise ValueError(f'distortion_coeffs: {key[1]} takes no coefficients, got {len(coeffs)}')
    if n_dist and len(coeffs) != n_dist:
        raise ValueError(f'distortion_coeffs: {key[1]} needs {n_dist} values, got {len(coeffs)}')
    if len(resolution) != 2:
        raise ValueError(f'resolution: must be [width, height], got {list(resolution)}')
    intrinsics = [float(v) for v in intrinsics]
    _check_values(cls, key[1], intrinsics, coeffs, [float(r) for r in resolution], float(fov_deg))
    if n_dist == 0:
        coeffs = [0.0, 0.0, 0.0, 0.0] if cls in (PinholeRadtan, Omni) else []
    return cls(intrinsics, coeffs, [int(r) for r in resolution], fov_deg)
