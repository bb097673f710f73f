"""Synthetic scenes with close geometry across whole overlap bands, on the ray caster of
`sim` (same frames, primitives, texture prefiltering, rendering and cache).

Overlap azimuths are 0, +90, 180, -90 degrees (cam0-1, cam1-2, cam2-3, cam3-0); the body frame
is x right, y down, z forward.
- `indoor`: a room seen from inside, floor 1.3 m below the rig, ceiling 1.4 m above, walls 1.8-3.2 m
  away in the overlap directions (corners up to ~4.2 m), tiled floor, panelled ceiling, painted walls
  with posters, furniture at 1.5-2.6 m (cabinet, table, sofa, shelf); slow forward drift.
- `moving`: the same room, the rig translating at 1.5 m/s and yawing up to 25 degrees (3 s period):
  the depth in every band changes from group to group.
- `low_flight`: 2.5 m above textured ground, a long wall 3.5 m to the right, sheds and a parked
  van at 4-7 m ahead, behind and to the left, the far field scene's facades beyond; 3 m/s forward.
- `poles`: thin banded poles (4-8 cm radius) at 1.8-5 m and box obstacles at 1.2-3 m in every
  overlap, riding with the rig like the `near` obstacles, in front of the far field scene.
"""
from __future__ import annotations

import numpy as np

from openpano_ros.sim import primitives as prim
from openpano_ros.sim.config import CLOSE_SCENE_KINDS, OVERLAP_AZIMUTHS_DEG, SceneConfig
from openpano_ros.sim.field_scenes import far_background, occludes

VERSION = 1  # part of the sequence cache key of these kinds: raise it when a scene changes
# trajectory keywords per close scene kind (synthetic.trajectory)
MOTIONS: dict[str, dict[str, float]] = {
    'indoor': {'speed': 0.2, 'yaw_amp_deg': 3.0, 'yaw_period_s': 8.0},
    'moving': {'speed': 1.5, 'yaw_amp_deg': 25.0, 'yaw_period_s': 3.0},
    'low_flight': {'speed': 3.0, 'yaw_amp_deg': 4.0, 'yaw_period_s': 8.0},
    'poles': {'speed': 0.5, 'yaw_amp_deg': 3.0, 'yaw_period_s': 8.0},
}
ROOM_LO = (-2.0, -1.4, -2.4)  # room corners (m): x left wall, y ceiling, z back wall
ROOM_HI = (2.6, 1.3, 3.2)  # x right wall, y floor, z front wall
FLIGHT_HEIGHT_M = 2.5
_F32 = np.float32


class _Surface:
    """Texture of one room surface: base colour, waves, optional tile/panel grid and blobs."""

    def __init__(self, rng: np.random.Generator, colour, contrast: float, wavelengths: tuple[float, float],
                 grid: float = 0.0, blobs: float = 0.0, blob_colour=(0.15, 0.2, 0.35)) -> None:
        self.colour, self.contrast, self.grid = np.asarray(colour, _F32), contrast, grid
        self.waves = prim.Waves(rng, 2, np.geomspace(*wavelengths, 12))
        self.blobs = prim.Waves(rng, 2, np.geomspace(0.3, 1.2, 5)) if blobs else None
        self.blob_strength, self.blob_colour = blobs, blob_colour

    def __call__(self, uv: np.ndarray, s: np.ndarray) -> np.ndarray:
        rgb = prim.colour(self.colour) * (1 + self.contrast * self.waves(uv, s))
        if self.grid:
            local = (uv / self.grid) % 1.0 * self.grid - self.grid / 2
            seams = np.maximum(prim.coverage(np.abs(local[0]) - self.grid / 2, 0.012, s, 0.003),
                               prim.coverage(np.abs(local[1]) - self.grid / 2, 0.012, s, 0.003))
            rgb = prim.mix(rgb, self.colour * 0.55, seams)
        if self.blobs is not None:
            rgb = prim.mix(rgb, self.blob_colour, self.blob_strength * self.blobs.mask(uv, s, 0.01))
        return rgb


class _Room(prim.Primitive):
    """An axis-aligned room seen from inside: rays hit the face where they leave the box."""

    def __init__(self, rng: np.random.Generator, lo, hi) -> None:
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        wall = _Surface(rng, (0.62, 0.58, 0.50), 0.22, (0.06, 1.5), blobs=0.85)
        self.skins = {
            (1, 1): _Surface(rng, (0.52, 0.38, 0.26), 0.3, (0.04, 0.8), grid=0.5),  # floor tiles
            (1, -1): _Surface(rng, (0.80, 0.80, 0.78), 0.08, (0.1, 1.0), grid=0.6),  # ceiling panels
            (0, 1): wall, (0, -1): wall, (2, 1): wall,
            (2, -1): _Surface(rng, (0.45, 0.55, 0.60), 0.25, (0.05, 1.2), blobs=0.7, blob_colour=(0.7, 0.3, 0.2)),
        }

    def hit(self, o, d):
        far = np.full(d.shape[1], np.inf)
        for a in range(3):
            inv = 1.0 / np.where(np.abs(d[a]) > 1e-12, d[a], 1e-12)
            np.minimum(far, np.maximum((self.lo[a] - o[a]) * inv, (self.hi[a] - o[a]) * inv), out=far)
        return np.where(far > 1e-9, far, np.inf)

    def shade(self, p, d, t, footprint):
        q = (p - ((self.lo + self.hi) / 2)[:, None]) / ((self.hi - self.lo) / 2)[:, None]
        axis = np.abs(q).argmax(axis=0)
        cols = np.arange(p.shape[1])
        side = np.sign(q[axis, cols])
        normal = np.zeros_like(p)
        normal[axis, cols] = -side  # facing into the room
        uv = np.stack([np.where(axis == 0, p[2], p[0]), np.where(axis == 1, p[2], p[1])]).astype(_F32)
        s = prim.spread(footprint, t, (normal * d).sum(axis=0))
        rgb = np.empty((3, p.shape[1]), _F32)
        for (a, sign), skin in self.skins.items():
            sel = np.flatnonzero((axis == a) & (side == sign))
            if sel.size:
                rgb[:, sel] = skin(uv[:, sel], s[sel])
        return rgb * prim.lambert(normal)


def _furniture(rng: np.random.Generator, azimuth_deg: float, distance: float, width: float, top: float,
               bottom: float, depth: float, attached: bool = False) -> prim.Box:
    """A box whose front face is `distance` from the origin towards `azimuth_deg`, `width` across,
    from height y = top down to y = bottom (body y is down), `depth` thick."""
    az = np.radians(azimuth_deg)
    axis, lateral = np.array([np.sin(az), 0, np.cos(az)]), np.array([np.cos(az), 0, -np.sin(az)])
    corners = [axis * a + lateral * b for a in (distance, distance + depth) for b in (-width / 2, width / 2)]
    lo, hi = np.min(corners, axis=0), np.max(corners, axis=0)
    lo[1], hi[1] = top, bottom
    return prim.Box(np.round(lo, 9), np.round(hi, 9), prim.Patches(rng, max(width, bottom - top)), attached)


def _indoor(rng: np.random.Generator) -> list[prim.Primitive]:
    floor = ROOM_HI[1]
    room = _Room(rng, ROOM_LO, ROOM_HI)
    return [room,
            _furniture(rng, 8.0, 2.0, 0.9, floor - 1.9, floor, 0.45),  # cabinet ahead, right of the front overlap
            _furniture(rng, 85.0, 1.5, 0.9, floor - 0.75, floor, 0.6),  # table in the right overlap
            _furniture(rng, 188.0, 1.8, 1.0, floor - 0.8, floor, 0.5),  # sofa in the rear overlap
            _furniture(rng, -95.0, 1.6, 0.7, floor - 2.2, floor, 0.3)]  # shelf in the left overlap


def _low_flight(rng: np.random.Generator, cfg: SceneConfig) -> list[prim.Primitive]:
    h = cfg.ground_depth
    near = [prim.Box([3.5, h - 4.0, -15.0], [4.1, h, 25.0], prim.Windows(rng)),  # long wall to the right
            _furniture(rng, 5.0, 6.0, 3.0, h - 2.6, h, 2.5),  # shed ahead
            _furniture(rng, 178.0, 4.5, 2.5, h - 2.2, h, 2.0),  # shed behind
            _furniture(rng, -88.0, 5.0, 4.5, h - 1.9, h, 1.8)]  # van to the left
    for x, z in ((-3.0, 9.0), (2.5, -6.5), (-2.6, -4.0)):
        near.append(prim.Pole(rng, x, z, rng.uniform(0.08, 0.15), h - rng.uniform(4, 6), h))
    far = far_background(rng, cfg, pole_lateral=12.0)
    return [prim.Ground(rng, h)] + far + near


def _poles(rng: np.random.Generator, cfg: SceneConfig) -> list[prim.Primitive]:
    h = cfg.ground_depth
    boxes: list[prim.Primitive] = []  # one per overlap, in the order of OVERLAP_AZIMUTHS_DEG
    poles: list[prim.Primitive] = []
    for k, az in enumerate(OVERLAP_AZIMUTHS_DEG):
        box_distance = (1.2, 2.0, 3.0, 1.6)[k]
        offset = (-9.0, 8.0, -7.0, 9.0)[k]
        boxes.append(_furniture(rng, az + offset, box_distance, 0.45 * box_distance, -0.6, h, 0.3, attached=True))
        for delta, distance in ((-4.0, 1.8), (3.0, 2.7), (8.0, 5.0)):
            a = np.radians(az + delta + (k - 1.5))
            pole = prim.Pole(rng, distance * np.sin(a), distance * np.cos(a), rng.uniform(0.04, 0.08),
                             -rng.uniform(3, 6), h)
            pole.attached = True
            poles.append(pole)
    far = [p for p in far_background(rng, cfg, pole_lateral=12.0) if not occludes(p, boxes)]
    return [prim.Ground(rng, h)] + far + boxes + poles


def build(cfg: SceneConfig, rng: np.random.Generator) -> list[prim.Primitive]:
    """Primitives of a close scene kind (`synthetic.CLOSE_SCENE_KINDS`)."""
    if cfg.kind in ('indoor', 'moving'):
        return _indoor(rng)
    if cfg.kind == 'low_flight':
        return _low_flight(rng, cfg)
    if cfg.kind == 'poles':
        return _poles(rng, cfg)
    raise ValueError(f'not a close scene kind: {cfg.kind!r} (known: {", ".join(CLOSE_SCENE_KINDS)})')


def scene_config(kind: str, seed: int = 0) -> SceneConfig:
    """The SceneConfig of a scene kind with this module's settings (flight height of `low_flight`)."""
    if kind == 'low_flight':
        return SceneConfig(kind=kind, seed=seed, ground_depth=FLIGHT_HEIGHT_M)
    return SceneConfig(kind=kind, seed=seed)
