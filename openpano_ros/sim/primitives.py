"""Building blocks of the synthetic scenes: procedural textures (sums of prefiltered sinusoids, so
a texture is band-limited at the ray's footprint) and ray-traceable primitives (ground plane,
boxes with windows and patches, poles, a dome) with Lambert shading under one sun. Rays, points
and colours are stored as columns: (3, n) arrays."""
from __future__ import annotations

import numpy as np

DOME_MIN_WAVELENGTH_DEG = 5.0  # finest texture of the sphere scene (resolved by a 320-wide ERP)
_F32 = np.float32

SUN = np.array([0.45, -0.75, -0.48]) / np.linalg.norm([0.45, -0.75, -0.48])  # towards the sun


class Waves:
    """Sum of random sinusoids of a D-dim coordinate, prefiltered by a Gaussian of width `spread`."""

    def __init__(self, rng: np.random.Generator, dim: int, wavelengths: np.ndarray, slope: float = 0.5) -> None:
        dirs = rng.normal(size=(len(wavelengths), dim))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        knorm = 2 * np.pi / wavelengths
        self.k = (dirs * knorm[:, None]).astype(_F32)
        self.knorm = knorm.astype(_F32)[:, None]
        amp = wavelengths ** slope
        amp /= np.sqrt(0.5 * np.sum(amp ** 2))  # unit RMS
        self.amp = amp.astype(_F32)
        self.phase = rng.uniform(0, 2 * np.pi, (len(wavelengths), 1)).astype(_F32)
        self.grad = float(np.sqrt(0.5 * np.sum((amp * knorm) ** 2)))  # RMS |gradient|

    def __call__(self, x: np.ndarray, spread: np.ndarray) -> np.ndarray:
        arg = self.k @ x
        arg += self.phase
        np.sin(arg, out=arg)
        blurred = self.knorm[:, 0] * spread.max(initial=0) > 0.02  # skip prefilter factors ~1
        if blurred.any():
            arg[blurred] *= np.exp(-0.5 * (self.knorm[blurred] * spread) ** 2)
        return self.amp @ arg

    def mask(self, x: np.ndarray, spread: np.ndarray, edge: float) -> np.ndarray:
        """Antialiased 0/1 blobs where the waves are positive; edges at least `edge` wide."""
        return np.clip(self(x, spread) / (self.grad * np.maximum(spread, edge)) + 0.5, 0, 1)


def coverage(distance: np.ndarray, half_width: float, spread: np.ndarray, edge: float) -> np.ndarray:
    """Antialiased coverage of a band |distance| < half_width."""
    return np.clip((half_width - np.abs(distance)) / np.maximum(spread, edge) + 0.5, 0, 1)


def colour(colour) -> np.ndarray:
    colour = np.asarray(colour, _F32)
    return colour[:, None] if colour.ndim == 1 else colour


def mix(a, b, weight: np.ndarray) -> np.ndarray:
    a = colour(a)
    return a + (colour(b) - a) * weight


def lambert(normal: np.ndarray) -> np.ndarray:
    return (0.62 + 0.38 * np.clip(SUN @ normal, 0, 1)).astype(_F32)


def spread(footprint: np.ndarray, t: np.ndarray, cos_incidence: np.ndarray | float) -> np.ndarray:
    """Texture prefilter width at the hit: half the sample spacing, stretched by the incidence."""
    return (0.5 * footprint * t / np.maximum(np.abs(cos_incidence), 0.05)).astype(_F32)


class Primitive:
    attached = False  # True: fixed in the body frame
    bound: tuple[np.ndarray, float] | None = None  # bounding sphere (centre, radius); None = everywhere
    reflective = False  # True: `reflect(p, d) -> (mirrored directions, weight (n,))` mixes in what they see
    moving = False  # True: `at(time_s)` gives the primitive where it is at that scene time

    # what every primitive has, or has where its flag above says so
    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Distance along the rays o (3,) or (3, N) + t d (3, N) to the first hit (inf where none)."""
        raise NotImplementedError

    def shade(self, p: np.ndarray, d: np.ndarray, t: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Colour (3, N) of the hit points p seen along d at distance t."""
        raise NotImplementedError

    def reflect(self, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def at(self, time_s: float) -> Primitive:
        raise NotImplementedError


class Ground(Primitive):
    def __init__(self, rng: np.random.Generator, height: float) -> None:
        self.height = height
        self.waves = Waves(rng, 2, np.geomspace(0.12, 9.0, 20))
        self.tint = Waves(rng, 2, np.geomspace(1.5, 14.0, 5))
        self.blobs = Waves(rng, 2, np.geomspace(0.8, 4.0, 5))
        angles = rng.uniform(0, np.pi, 4)
        lines = [(np.cos(a), np.sin(a), rng.uniform(-15, 15)) for a in angles]
        lines += [(1.0, 0.0, -4.0), (1.0, 0.0, 4.0)]  # the edges of a track along the corridor
        self.lines = np.array(lines, _F32)

    def hit(self, o, d):
        with np.errstate(divide='ignore', invalid='ignore'):
            t = (self.height - o[1]) / d[1]
        return np.where((d[1] > 1e-12) & (t > 0), t, np.inf)

    def shade(self, p, d, t, footprint):
        xz = p[[0, 2]].astype(_F32)
        s = spread(footprint, t, d[1])
        rgb = mix((0.30, 0.36, 0.18), (0.46, 0.40, 0.24), np.clip(0.5 + 0.35 * self.tint(xz, s), 0, 1))
        rgb *= 1 + 0.28 * self.waves(xz, s)
        rgb = mix(rgb, (0.56, 0.47, 0.34), 0.8 * self.blobs.mask(xz, s, 0.02))
        lines = coverage(self.lines[:, :2] @ xz - self.lines[:, 2:], 0.12, s, 0.01).max(axis=0)
        return mix(rgb, (0.74, 0.72, 0.66), lines)


class Box(Primitive):
    """Axis-aligned box; `skin(face_uv (2, n), spread) -> colour (3, n)` paints its faces."""

    def __init__(self, lo, hi, skin, attached: bool = False) -> None:
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.skin, self.attached = skin, attached
        self.bound = ((self.lo + self.hi) / 2, float(np.linalg.norm(self.hi - self.lo) / 2))

    def hit(self, o, d):
        near, far = np.full(d.shape[1], -np.inf), np.full(d.shape[1], np.inf)
        for a in range(3):
            inv = 1.0 / np.where(np.abs(d[a]) > 1e-12, d[a], 1e-12)
            t1, t2 = (self.lo[a] - o[a]) * inv, (self.hi[a] - o[a]) * inv
            np.maximum(near, np.minimum(t1, t2), out=near)
            np.minimum(far, np.maximum(t1, t2), out=far)
        return np.where((near <= far) & (near > 1e-9), near, np.inf)

    def shade(self, p, d, t, footprint):
        q = (p - ((self.lo + self.hi) / 2)[:, None]) / ((self.hi - self.lo) / 2)[:, None]
        axis = np.abs(q).argmax(axis=0)
        cols = np.arange(p.shape[1])
        normal = np.zeros_like(p)
        normal[axis, cols] = np.sign(q[axis, cols])
        # face coordinates: (z, y) on x faces, (x, z) on y faces, (x, y) on z faces
        uv = np.stack([np.where(axis == 0, p[2], p[0]), np.where(axis == 1, p[2], p[1])]).astype(_F32)
        s = spread(footprint, t, (normal * d).sum(axis=0))
        return self.skin(uv, s) * lambert(normal)


class Windows:
    """Facade: wall with a grid of dark windows (long straight edges)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.wall = rng.uniform(0.45, 0.72) * np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.78, 0.95)])
        self.period = np.array([[rng.uniform(2.6, 3.6)], [rng.uniform(3.0, 3.6)]], _F32)
        self.window = self.period[:, 0] * np.array([rng.uniform(0.4, 0.6), 0.5], _F32)
        self.offset = rng.uniform(0, 1, (2, 1)).astype(_F32)
        self.noise = Waves(rng, 2, np.geomspace(1.0, 12.0, 5))

    def __call__(self, uv, s):
        local = ((uv / self.period + self.offset) % 1.0 - 0.5) * self.period
        cover = coverage(local[0], self.window[0] / 2, s, 0.01) * coverage(local[1], self.window[1] / 2, s, 0.01)
        wall = mix(self.wall * 0.9, self.wall * 1.1, np.clip(0.5 + 0.4 * self.noise(uv, s), 0, 1))
        return mix(wall, (0.10, 0.13, 0.18), cover)


class Patches:
    """High-contrast blobs over smooth waves, scaled to the obstacle's size."""

    def __init__(self, rng: np.random.Generator, size: float) -> None:
        self.colours = rng.uniform(0.08, 0.8, (2, 3))
        self.colours[1] = 0.85 - 0.8 * self.colours[0]
        self.blobs = Waves(rng, 2, size * np.geomspace(0.08, 0.3, 5))
        self.waves = Waves(rng, 2, size * np.geomspace(0.03, 0.5, 8))
        self.size = size

    def __call__(self, uv, s):
        rgb = mix(self.colours[0], self.colours[1], self.blobs.mask(uv, s, 0.004 * self.size))
        return rgb * (1 + 0.2 * self.waves(uv, s))


class Pole(Primitive):
    """Vertical banded cylinder from y_top (above the rig) down to the ground."""

    def __init__(self, rng: np.random.Generator, x: float, z: float, radius: float, y_top: float,
                 ground: float) -> None:
        self.x, self.z, self.radius, self.y_top, self.y_bottom = x, z, radius, y_top, ground
        self.colour = rng.uniform(0.45, 0.7) * np.ones(3)
        self.band = (rng.uniform(1.0, 2.0), rng.uniform(0.15, 0.35))
        half_h = (ground - y_top) / 2
        self.bound = (np.array([x, y_top + half_h, z]), float(np.hypot(radius, half_h)))

    def hit(self, o, d):
        wx, wz = o[0] - self.x, o[2] - self.z
        a = d[0] * d[0] + d[2] * d[2]
        b = wx * d[0] + wz * d[2]
        disc = b * b - a * (wx * wx + wz * wz - self.radius ** 2)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = (-b - np.sqrt(disc)) / a
        y = o[1] + t * d[1]
        ok = (disc >= 0) & (a > 1e-18) & (t > 1e-9) & (y >= self.y_top) & (y <= self.y_bottom)
        return np.where(ok, t, np.inf)

    def shade(self, p, d, t, footprint):
        normal = np.stack([(p[0] - self.x) / self.radius, np.zeros_like(p[0]), (p[2] - self.z) / self.radius])
        s = spread(footprint, t, (normal * d).sum(axis=0))
        period, width = self.band
        dark = coverage((p[1].astype(_F32) / period) % 1.0 * period - period / 2, width / 2, s, 0.01)
        return mix(self.colour, self.colour * 0.25, dark) * lambert(normal)


class Dome(Primitive):
    """The sphere scene: radius r about the world origin, seen from inside; texture of direction."""

    def __init__(self, rng: np.random.Generator, radius: float) -> None:
        self.radius = radius
        self.channels = [Waves(rng, 3, np.radians(np.geomspace(15.0, 70.0, 4)), 0.8) for _ in range(3)]
        self.detail = Waves(rng, 3, np.radians(np.geomspace(DOME_MIN_WAVELENGTH_DEG, 20.0, 32)), 0.3)
        self.blobs = Waves(rng, 3, np.radians(np.geomspace(10.0, 40.0, 12)))

    def hit(self, o, d):
        b = (o[0] * d[0] + o[1] * d[1]) + o[2] * d[2]
        c = (o[0] * o[0] + o[1] * o[1]) + o[2] * o[2] - self.radius ** 2
        t = -b + np.sqrt(np.maximum(b * b - c, 0))
        return np.where(c < 0, t, np.inf)

    def shade(self, p, d, t, footprint):
        u = (p / self.radius).astype(_F32)
        s = spread(footprint, t / self.radius, 1.0)
        rgb = np.stack([0.42 + 0.1 * w(u, s) for w in self.channels]) * (1 + 0.18 * self.detail(u, s))
        rgb = mix(rgb * 0.7, rgb * 1.25, self.blobs.mask(u, s, np.radians(1.5)))
        return 0.9 * np.tanh(rgb / 0.9)  # soft limit: no saturation, even with gains up to ~1.1


def sky(d: np.ndarray) -> np.ndarray:
    return mix((0.74, 0.78, 0.84), (0.40, 0.55, 0.80), np.sqrt(np.clip(-d[1], 0, 1)).astype(_F32))
