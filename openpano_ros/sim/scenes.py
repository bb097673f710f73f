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

What real images have (each with its true depth and true ERP like the scenes above):
- `specular`: a lobby (walls 2.6-4 m away, posters, furniture) with a polished stone floor: its
  tiles mixed with a mirror image of the room (one bounce, 35 % straight down to ~85 % at grazing
  angles), so the floor's reflections match at the depth of the mirrored walls; the true depth is
  the floor's own surface.
- `blank_walls`: a small room, its walls 1.5-2 m away in every overlap painted uniformly (contrast
  ~1 %, no posters), a tiled floor, a panelled ceiling and one door; nothing to match on the walls.
- `walkers`: the `indoor` room with five people (textured cylinders, 1.2-1.55 m/s, back and forth
  across the overlaps at 1.2-2.6 m); the cameras are triggered at 0, 5, 15 and 20 ms after the
  nominal stamp (`SceneConfig.trigger_offsets_s`), so each camera sees them (and the slowly
  drifting rig) at its own time; the true ERP and depth are those of the nominal time.
- `exposure`: the `indoor` room rendered with per-camera exposure and white-balance gains
  (`config.EXPOSURE_PHOTOMETRIC` unless the sequence's photometry sets gains).
- `rig_body`: the `low_flight` scene with the rig's own body painted into every view (`sim.rig_body`:
  an untextured plate, an arm, a landing-gear leg and a propeller, per-frame exposure and noise);
  the true ERP and depth are the scene's without the body (no masks are given).
"""
from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from openpano_ros.sim import primitives as prim
from openpano_ros.sim.config import (
    CLOSE_SCENE_KINDS,
    EXPOSURE_PHOTOMETRIC,
    OVERLAP_AZIMUTHS_DEG,
    Photometric,
    SceneConfig,
)
from openpano_ros.sim.field_scenes import far_background, occludes

VERSION = 1  # part of the sequence cache key of these kinds: raise it when a scene changes
_SLOW = {'speed': 0.2, 'yaw_amp_deg': 3.0, 'yaw_period_s': 8.0}
# trajectory keywords per close scene kind (synthetic.trajectory)
MOTIONS: dict[str, dict[str, float]] = {
    'indoor': dict(_SLOW),
    'moving': {'speed': 1.5, 'yaw_amp_deg': 25.0, 'yaw_period_s': 3.0},
    'low_flight': {'speed': 3.0, 'yaw_amp_deg': 4.0, 'yaw_period_s': 8.0},
    'poles': {'speed': 0.5, 'yaw_amp_deg': 3.0, 'yaw_period_s': 8.0},
    'specular': {'speed': 0.3, 'yaw_amp_deg': 4.0, 'yaw_period_s': 8.0},
    'blank_walls': dict(_SLOW), 'walkers': dict(_SLOW), 'exposure': dict(_SLOW),
    'rig_body': {'speed': 3.0, 'yaw_amp_deg': 4.0, 'yaw_period_s': 8.0},
}
LOBBY_LO, LOBBY_HI = (-3.4, -2.2, -2.6), (2.8, 1.3, 4.0)
BLANK_LO, BLANK_HI = (-1.6, -1.4, -1.7), (1.5, 1.3, 2.0)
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
    """An axis-aligned room seen from inside: rays hit the face where they leave the box
    (`skins`: the default painted walls, tiled floor and panelled ceiling, from `rng`)."""

    def __init__(self, rng: np.random.Generator, lo, hi, skins: dict | None = None) -> None:
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        if skins is None:
            wall = _Surface(rng, (0.62, 0.58, 0.50), 0.22, (0.06, 1.5), blobs=0.85)
            skins = {
                (1, 1): _Surface(rng, (0.52, 0.38, 0.26), 0.3, (0.04, 0.8), grid=0.5),  # floor tiles
                (1, -1): _Surface(rng, (0.80, 0.80, 0.78), 0.08, (0.1, 1.0), grid=0.6),  # ceiling panels
                (0, 1): wall, (0, -1): wall, (2, 1): wall,
                (2, -1): _Surface(rng, (0.45, 0.55, 0.60), 0.25, (0.05, 1.2), blobs=0.7,
                                  blob_colour=(0.7, 0.3, 0.2)),
            }
        self.skins = skins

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


class _MirrorFloor(prim.Primitive):
    """Polished floor 1 mm above a room's floor (which it hides): tiles mixed with one mirrored bounce,
    weighted 35 % straight down to 85 % at grazing incidence (Schlick's Fresnel curve)."""

    reflective = True

    def __init__(self, rng: np.random.Generator, height: float) -> None:
        self.height = height - 1e-3
        self.skin = _Surface(rng, (0.42, 0.40, 0.38), 0.18, (0.03, 0.6), grid=0.8)

    def hit(self, o, d):
        with np.errstate(divide='ignore', invalid='ignore'):
            t = (self.height - o[1]) / d[1]
        return np.where((d[1] > 1e-12) & (t > 0), t, np.inf)

    def shade(self, p, d, t, footprint):
        uv = p[[0, 2]].astype(_F32)
        return self.skin(uv, prim.spread(footprint, t, d[1])) * prim.lambert(np.array([[0.0], [-1.0], [0.0]]))

    def reflect(self, p, d):
        weight = 0.35 + 0.5 * (1 - np.abs(d[1])) ** 5
        return d * np.array([[1.0], [-1.0], [1.0]]), weight.astype(_F32)


class _Walker(prim.Pole):
    """A person: a textured upright cylinder (head, patterned shirt, dark trousers) walking back and
    forth at `speed` along `length` metres of the line from (x, z) towards `heading` (unit (x, z))."""

    moving = True

    def __init__(self, rng: np.random.Generator, x: float, z: float, heading, length: float, speed: float,
                 floor: float, height: float = 1.75, radius: float = 0.21) -> None:
        self.start, self.heading = np.array([x, z]), np.asarray(heading, float)
        self.length, self.speed, self.phase = length, speed, rng.uniform(0.2, 0.8)
        self.radius, self.y_top, self.y_bottom = radius, floor - height, floor
        self.shirt = rng.uniform(0.15, 0.85, 3)
        self.pattern = prim.Waves(rng, 2, np.geomspace(0.04, 0.3, 6))
        self.place(0.0)

    def place(self, time_s: float) -> None:
        """Move to where the walker is at `time_s` (triangle wave: constant speed between the turns)."""
        u = (time_s * self.speed / self.length + self.phase) % 2.0
        self.x, self.z = self.start + self.heading * self.length * (1 - abs(u - 1))
        half_h = (self.y_bottom - self.y_top) / 2
        self.bound = (np.array([self.x, self.y_top + half_h, self.z]), float(np.hypot(self.radius, half_h)))

    def at(self, time_s: float) -> _Walker:
        walker = copy.copy(self)
        walker.place(time_s)
        return walker

    def shade(self, p, d, t, footprint):
        normal = np.stack([(p[0] - self.x) / self.radius, np.zeros_like(p[0]), (p[2] - self.z) / self.radius])
        s = prim.spread(footprint, t, (normal * d).sum(axis=0))
        uv = np.stack([np.arctan2(normal[0], normal[2]) * self.radius, p[1]]).astype(_F32)
        height = self.y_bottom - p[1]
        rgb = prim.mix(self.shirt * 0.6, self.shirt, self.pattern.mask(uv, s, 0.01))
        rgb = prim.mix(rgb, (0.12, 0.12, 0.16), prim.coverage(height - 0.45, 0.45, s, 0.01))  # trousers
        rgb = prim.mix(rgb, (0.78, 0.58, 0.45), prim.coverage(height - 1.62, 0.13, s, 0.01))  # head
        return rgb * prim.lambert(normal)


def _specular(rng: np.random.Generator) -> list[prim.Primitive]:
    floor = LOBBY_HI[1]
    return [_Room(rng, LOBBY_LO, LOBBY_HI), _MirrorFloor(rng, floor),
            _furniture(rng, 12.0, 3.0, 1.6, floor - 1.1, floor, 0.6),  # reception desk ahead
            _furniture(rng, 80.0, 2.2, 0.5, floor - 2.4, floor, 0.5),  # pillar, right
            _furniture(rng, 185.0, 2.0, 1.4, floor - 0.45, floor, 0.5),  # bench behind
            _furniture(rng, -100.0, 2.6, 0.6, floor - 1.2, floor, 0.6)]  # plant box, left


def _blank_walls(rng: np.random.Generator) -> list[prim.Primitive]:
    wall = _Surface(rng, (0.84, 0.83, 0.79), 0.012, (0.8, 3.0))
    skins = {(1, 1): _Surface(rng, (0.50, 0.42, 0.34), 0.25, (0.04, 0.8), grid=0.5),
             (1, -1): _Surface(rng, (0.80, 0.80, 0.78), 0.08, (0.1, 1.0), grid=0.6),
             (0, 1): wall, (0, -1): wall, (2, 1): wall, (2, -1): wall}
    floor = BLANK_HI[1]
    door = prim.Box([BLANK_LO[0], floor - 2.05, 0.6], [BLANK_LO[0] + 0.03, floor, 1.5],
                    prim.Patches(rng, 0.9))  # left wall, beside its overlap
    return [_Room(rng, BLANK_LO, BLANK_HI, skins), door]


def _walkers(rng: np.random.Generator) -> list[prim.Primitive]:
    floor = ROOM_HI[1]
    # across the overlaps 0, +90, 180, -90 degrees, in front of the furniture there
    paths = [((-1.2, 1.6), (1, 0), 1.35), ((1.25, -1.2), (0, 1), 1.2), ((1.2, -1.4), (-1, 0), 1.55),
             ((-1.2, 1.2), (0, -1), 1.4)]
    people = [_Walker(rng, x, z, heading, 2.4, speed, floor) for (x, z), heading, speed in paths]
    return _indoor(rng) + people


def _low_flight(rng: np.random.Generator, cfg: SceneConfig) -> list[prim.Primitive]:
    h = cfg.ground_depth
    near: list[prim.Primitive] = [
        prim.Box([3.5, h - 4.0, -15.0], [4.1, h, 25.0], prim.Windows(rng)),  # long wall to the right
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
    if cfg.kind in ('indoor', 'moving', 'exposure'):
        return _indoor(rng)
    if cfg.kind in ('low_flight', 'rig_body'):
        return _low_flight(rng, cfg)
    if cfg.kind == 'specular':
        return _specular(rng)
    if cfg.kind == 'blank_walls':
        return _blank_walls(rng)
    if cfg.kind == 'walkers':
        return _walkers(rng)
    if cfg.kind == 'poles':
        return _poles(rng, cfg)
    raise ValueError(f'not a close scene kind: {cfg.kind!r} (known: {", ".join(CLOSE_SCENE_KINDS)})')


def scene_config(kind: str, seed: int = 0, trigger_offsets_s: tuple[float, ...] | None = None) -> SceneConfig:
    """The SceneConfig of a scene kind with this module's settings (flight height of `low_flight` and
    `rig_body`); `trigger_offsets_s` (per camera, s) overrides the kind's (`SceneConfig`)."""
    if kind in ('low_flight', 'rig_body'):
        return SceneConfig(kind=kind, seed=seed, ground_depth=FLIGHT_HEIGHT_M, trigger_offsets_s=trigger_offsets_s)
    return SceneConfig(kind=kind, seed=seed, trigger_offsets_s=trigger_offsets_s)


def scene_photometric(kind: str, photometric: Photometric) -> Photometric:
    """The photometry a sequence of `kind` is rendered with: `exposure` brings its per-camera gains
    (`EXPOSURE_PHOTOMETRIC`) unless `photometric` has gains; other kinds render `photometric`."""
    if kind == 'exposure' and not photometric.gains:
        return replace(photometric, gains=EXPOSURE_PHOTOMETRIC.gains)
    return photometric
