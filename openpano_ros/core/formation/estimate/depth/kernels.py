"""numba kernels of the depth estimate: lookups in tables over inverse depth (where a camera sees
the point at inverse depth s on each ray), linear between the table's depths, the photometric
difference of two cameras' images read through them and the transport of a band map to another
pose. Compiled nogil and cached; each has a numpy reference in
test/core/formation/estimate/depth/test_depth_kernels.py."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

INVALID = -10.0  # map value of a pixel a camera does not see (as project_body_points writes)


@njit(cache=True, nogil=True)
def table_lookup(table: np.ndarray, s: np.ndarray, s_min: float, s_max: float) -> np.ndarray:
    """(N, C) float32: rows of `table` (K, N, C), tabled at K inverse depths spread evenly over
    [s_min, s_max], interpolated linearly at s (N,) (clipped to the range)."""
    depths, count, channels = table.shape
    out = np.empty((count, channels), np.float32)
    scale = (depths - 1) / (s_max - s_min)
    for i in range(count):
        position = (min(max(s[i], s_min), s_max) - s_min) * scale
        k = min(int(position), depths - 2)
        frac = position - k
        for c in range(channels):
            out[i, c] = (1.0 - frac) * table[k, i, c] + frac * table[k + 1, i, c]
    return out


@njit(cache=True, nogil=True)
def tabled_maps(xy: np.ndarray, valid: np.ndarray, s: np.ndarray, s_min: float,
                s_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remap maps x, y (N,) float32 and validity (N,) of the points at inverse depths s (N,) from
    a camera's table `xy` (K, N, 2) / `valid` (K, N) over [s_min, s_max]: interpolated linearly,
    valid where both depths around s are (the one s is at, at a table depth; INVALID where not)."""
    depths, count = valid.shape
    x, y = np.empty(count, np.float32), np.empty(count, np.float32)
    seen = np.empty(count, np.bool_)
    scale = (depths - 1) / (s_max - s_min)
    for i in range(count):
        position = (min(max(s[i], s_min), s_max) - s_min) * scale
        k = min(int(position), depths - 2)
        frac = position - k
        ok = (valid[k, i] or frac == 1.0) and (valid[k + 1, i] or frac == 0.0)
        seen[i] = ok
        if ok:
            x[i] = (1.0 - frac) * xy[k, i, 0] + frac * xy[k + 1, i, 0]
            y[i] = (1.0 - frac) * xy[k, i, 1] + frac * xy[k + 1, i, 1]
        else:
            x[i] = INVALID
            y[i] = INVALID
    return x, y, seen


@njit(cache=True, nogil=True, inline='always', error_model='numpy', fastmath=True)
def _bilinear(image: np.ndarray, x: float, y: float) -> float:
    """image at (x, y), bilinear, coordinates clamped to the image (edges replicated)."""
    height, width = image.shape
    x, y = min(max(x, 0.0), width - 1.0), min(max(y, 0.0), height - 1.0)
    x0, y0 = min(int(x), width - 2), min(int(y), height - 2)
    fx, fy = x - x0, y - y0
    top = (1.0 - fx) * image[y0, x0] + fx * image[y0, x0 + 1]
    bottom = (1.0 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]
    return (1.0 - fy) * top + fy * bottom


@njit(cache=True, nogil=True, error_model='numpy', fastmath=True)
def tabled_difference(image_a: np.ndarray, xy_a: np.ndarray, valid_a: np.ndarray, image_b: np.ndarray,
                      xy_b: np.ndarray, valid_b: np.ndarray, s: np.ndarray, s_min: float,
                      s_max: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) float32: image_a where camera a shows the point at inverse depth s (N,) less image_b
    where camera b does (both from their tables, as `tabled_maps`; bilinear), and 1 where both see
    it, else 0 (and a difference of 0)."""
    depths, count = valid_a.shape
    difference, weight = np.zeros(count, np.float32), np.zeros(count, np.float32)
    scale = (depths - 1) / (s_max - s_min)
    for i in range(count):
        position = (min(max(s[i], s_min), s_max) - s_min) * scale
        k = min(int(position), depths - 2)
        frac = position - k
        if not ((valid_a[k, i] or frac == 1.0) and (valid_a[k + 1, i] or frac == 0.0)
                and (valid_b[k, i] or frac == 1.0) and (valid_b[k + 1, i] or frac == 0.0)):
            continue
        xa = (1.0 - frac) * xy_a[k, i, 0] + frac * xy_a[k + 1, i, 0]
        ya = (1.0 - frac) * xy_a[k, i, 1] + frac * xy_a[k + 1, i, 1]
        xb = (1.0 - frac) * xy_b[k, i, 0] + frac * xy_b[k + 1, i, 0]
        yb = (1.0 - frac) * xy_b[k, i, 1] + frac * xy_b[k + 1, i, 1]
        difference[i] = _bilinear(image_a, xa, ya) - _bilinear(image_b, xb, yb)
        weight[i] = 1.0
    return difference, weight


@njit(cache=True, nogil=True, error_model='numpy')
def _wrapped(value: float, width: float) -> float:
    """value modulo width, in [0, width) (numpy's mod)."""
    return value - width * math.floor(value / width)


@njit(cache=True, nogil=True, error_model='numpy')
def transported_map(rays: np.ndarray, inverse_depth: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                    start: float, width: int, height: int, vertical_span: float, iterations: int) -> np.ndarray:
    """(H, W) float32: a band map `inverse_depth` (H, W) on the body rays `rays` (H, W, 3) of an ERP
    of `width` x `height` (`vertical_span` rad; the band's first column `start`) estimated at a source
    pose, seen from another pose (X_source = rotation @ X + translation): per ray the fixed point
    where the point at the current inverse depth, seen from the source, takes the source map's
    depth (bilinear, edges replicated) along its direction, `iterations` steps."""
    rows, cols = inverse_depth.shape
    out = np.empty((rows, cols), np.float32)
    middle = cols / 2.0
    for r in range(rows):
        for c in range(cols):
            s = inverse_depth[r, c]
            for _ in range(iterations):
                px, py, pz = rays[r, c, 0] / s, rays[r, c, 1] / s, rays[r, c, 2] / s
                sx = rotation[0, 0] * px + rotation[0, 1] * py + rotation[0, 2] * pz + translation[0]
                sy = rotation[1, 0] * px + rotation[1, 1] * py + rotation[1, 2] * pz + translation[1]
                sz = rotation[2, 0] * px + rotation[2, 1] * py + rotation[2, 2] * pz + translation[2]
                norm = math.sqrt(sx * sx + sy * sy + sz * sz)
                dx, dy, dz = sx / norm, sy / norm, sz / norm
                u = _wrapped((math.atan2(dx, dz) + math.pi) * width / (2 * math.pi), width)
                v = (math.atan2(dy, math.hypot(dx, dz)) / vertical_span + 0.5) * (height - 1)
                column = _wrapped(u - (start + middle) + width / 2.0, width) - width / 2.0 + middle
                s_source = _bilinear(inverse_depth, column, v)
                qx, qy = dx / s_source - translation[0], dy / s_source - translation[1]
                qz = dz / s_source - translation[2]
                s = np.float32(1.0 / math.sqrt(qx * qx + qy * qy + qz * qz))
            out[r, c] = s
    return out


@njit(cache=True, nogil=True, inline='always')
def _unit64(v: np.ndarray) -> tuple[float, float, float]:
    """The float64 unit vector of a 3-vector."""
    x, y, z = np.float64(v[0]), np.float64(v[1]), np.float64(v[2])
    length = math.sqrt(x * x + y * y + z * z)
    return x / length, y / length, z / length


@njit(cache=True, nogil=True, error_model='numpy')
def triangulated_inverse_depth(centre_a: np.ndarray, rays_a: np.ndarray, centre_b: np.ndarray, rays_b: np.ndarray,
                               s_min: float, s_max: float) -> np.ndarray:
    """(H, W) float32: per pixel the inverse distance from the body origin of the midpoint of the
    closest approach of the unit ray `rays_a` (H, W, 3) from `centre_a` and the ray `rays_b` (H, W, 3)
    from `centre_b`, clipped to [s_min, s_max]; s_min where the rays do not converge in front of both
    centres. Both rays are normalized in float64 first: a far point's rays are nearly parallel
    (1 - cos^2 ~ 1e-6 at 20 m), and the 5e-8 by which a float32 unit vector's length is off would
    move its depth by ~10 %."""
    rows, cols = rays_a.shape[:2]
    out = np.empty((rows, cols), np.float32)
    w0 = centre_a - centre_b
    for r in range(rows):
        for c in range(cols):
            ax, ay, az = _unit64(rays_a[r, c])
            bx, by, bz = _unit64(rays_b[r, c])
            cosine = ax * bx + ay * by + az * bz
            d = ax * w0[0] + ay * w0[1] + az * w0[2]
            e = bx * w0[0] + by * w0[1] + bz * w0[2]
            denom = 1.0 - cosine * cosine
            s = s_min
            if denom > 1e-12:
                t_a, t_b = (cosine * e - d) / denom, (e - cosine * d) / denom
                if t_a > 0 and t_b > 0:
                    mx = 0.5 * (centre_a[0] + t_a * ax + centre_b[0] + t_b * bx)
                    my = 0.5 * (centre_a[1] + t_a * ay + centre_b[1] + t_b * by)
                    mz = 0.5 * (centre_a[2] + t_a * az + centre_b[2] + t_b * bz)
                    s = min(max(1.0 / math.sqrt(mx * mx + my * my + mz * mz), s_min), s_max)
            out[r, c] = s
    return out
