"""Synthetic field rig: a ray-cast scene rendered into the fisheye views of a rig (numpy + OpenCV).

Frames: the world frame W is the body frame B at the trajectory's start (x right, y down,
z forward). The ground is the plane y = +ground_depth. Scene kinds:
- `far`: textured ground, buildings with window grids 20-60 m from the flight corridor, poles
  at >= 12 m from it (everything but the ground is >= ~12 m away).
- `near`: `far` plus one textured box obstacle per camera overlap, centred on the overlap
  azimuths 0, +90, 180, -90 degrees (overlaps cam0-1, cam1-2, cam2-3, cam3-0), its front face
  at the configured distance from the body origin. The obstacles ride with the rig (they are
  fixed in B), so their distance holds over a whole sequence; poles are 3-15 m from the corridor.
- `sphere`: all geometry on a sphere of radius `sphere_radius` about the world origin, with a
  smooth texture of direction (sequences of this kind only rotate, so depth stays r).
- `indoor`, `low_flight`, `poles`, `moving`: scenes with close geometry across whole overlap
  bands, built in `evaluation.scenes` from the primitives here (with their own motions).

Textures are band-limited: each ray carries its angular sample spacing ("footprint") and the
procedural texture is prefiltered with a Gaussian of the footprint's size at the hit.
Rendering supersamples SUPERSAMPLE x SUPERSAMPLE rays per pixel with a box filter.
Rendered sequences are cached on disk, one file per image, written atomically.

Longer than most modules (~570 lines): the scene, its ray casting, the parallel rendering into
any rig and the sequence cache share the footprint bookkeeping; the building blocks are in
evaluation.scene_primitives, the close scenes in evaluation.scenes.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.geometry.camera_models import CameraModel
from openpano_ros.core.geometry.erp import ErpGrid, angles_to_rays
from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.core.pipeline.group import Group
from openpano_ros.evaluation import scene_primitives as prim

CLOSE_SCENE_KINDS = ('indoor', 'low_flight', 'poles', 'moving')  # built by evaluation.scenes
SCENE_KINDS = ('far', 'near', 'sphere') + CLOSE_SCENE_KINDS
OVERLAP_AZIMUTHS_DEG = (0.0, 90.0, 180.0, -90.0)  # overlaps cam0-1, cam1-2, cam2-3, cam3-0
NEAR_DISTANCES = (1.5, 3.0, 8.0, 25.0)
SUPERSAMPLE = 2
STAMP0_NS = 1_700_000_000_000_000_000
CACHE_VERSION = 1
_BAND_RAYS = 1 << 18  # sub-sample rays per worker job
_AZ_BINS = 720
_F32 = np.float32


@dataclass(frozen=True)
class SceneConfig:
    """What to build; `obstacle_distances` per overlap (0-1, 1-2, 2-3, 3-0) or one for all."""

    kind: str = 'near'
    seed: int = 0
    obstacle_distances: tuple[float, float, float, float] | float = NEAR_DISTANCES
    sphere_radius: float = 4.0
    ground_depth: float = 4.0  # flight height above the ground plane (m)
    extent: float = 60.0  # length (m) of the flight corridor along +z that the scene covers

    def __post_init__(self) -> None:
        if self.kind not in SCENE_KINDS:
            raise ValueError(f'kind must be one of {SCENE_KINDS}, got {self.kind!r}')
        dist = self.obstacle_distances
        dist = (float(dist),) * 4 if np.isscalar(dist) else tuple(float(d) for d in dist)
        if len(dist) != 4 or min(dist) <= 0:
            raise ValueError(f'obstacle_distances: need 4 positive values, got {dist}')
        object.__setattr__(self, 'obstacle_distances', dist)


@dataclass(frozen=True)
class Photometric:
    """Per-camera gains (scalar or RGB each; empty = 1), vignetting strength, noise (8-bit units)."""

    gains: tuple[float | tuple[float, float, float], ...] = ()
    vignetting: float = 0.0  # brightness at the edge of the field of view is 1 - vignetting
    noise_sigma: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, 'gains', tuple(float(g) if np.isscalar(g) else tuple(map(float, g))
                                                for g in self.gains))

    def gain(self, index: int) -> np.ndarray:
        """RGB multiplier of camera `index`."""
        return np.broadcast_to(np.asarray(self.gains[index] if self.gains else 1.0, _F32), (3,))


# field-like photometry: unequal colour gains, fisheye vignetting and sensor noise
FIELD_PHOTOMETRIC = Photometric(gains=((1.0, 1.0, 1.0), (0.85, 0.9, 0.95), (1.1, 1.06, 1.0),
                                       (0.92, 0.97, 0.88)), vignetting=0.35, noise_sigma=1.5)
PHOTOMETRY = {'field': FIELD_PHOTOMETRIC, 'none': Photometric()}  # by name (CLI and node parameters)


@dataclass(eq=False)
class SyntheticGroup(Group):
    """A group of a synthetic sequence (`index` its place in it) with its ground truth: the rig's
    pose (`pose`), and with a grid the true ERP and true depth along each ERP ray."""

    erp: np.ndarray | None = None
    depth: np.ndarray | None = None


# hit(o, d): o (3,) or (3, n), d (3, n) -> ray length (n,), inf on a miss
# shade(p, d, t, footprint): hit points (3, n) -> colour (3, n) float32


# ---------------------------------------------------------------- scene

def _azimuth_range(centre: np.ndarray, radius: float, origin: np.ndarray) -> tuple[float, float] | None:
    """Azimuth interval (radians, may pass +-pi) of the rays from origin that can hit a sphere; None: all."""
    w = centre - origin
    dist = float(np.linalg.norm(w))
    if dist <= radius:
        return None
    half = np.arcsin(radius / dist)
    elev = np.arcsin(abs(w[1]) / dist)
    if elev + half >= np.pi / 2 - 1e-6:
        return None
    spread = np.arcsin(min(1.0, np.sin(half) / np.cos(elev))) + 1e-3
    az = np.arctan2(w[0], w[2])
    return az - spread, az + spread


class _Sectors:
    """Azimuth order of rays, so that each bounded primitive gets the contiguous run(s) of its sector."""

    def __init__(self, d: np.ndarray, origin: np.ndarray, slack: float) -> None:
        az = np.arctan2(d[0], d[2])
        bins = np.minimum(((az + np.pi) * (_AZ_BINS / (2 * np.pi))).astype(np.int32), _AZ_BINS - 1)
        self.order = np.argsort(bins, kind='stable')
        self.edges = np.searchsorted(bins[self.order], np.arange(_AZ_BINS + 1))
        self.origin, self.slack = origin, slack

    def runs(self, bound: tuple[np.ndarray, float]) -> list[tuple[int, int]]:
        """[start, stop) ranges of the sorted rays that can hit a bounding sphere."""
        rng = _azimuth_range(bound[0], bound[1] + self.slack, self.origin)
        if rng is None:
            return [(0, len(self.order))]
        lo, hi = np.floor((np.array(rng) + np.pi) * (_AZ_BINS / (2 * np.pi))).astype(int)
        if hi - lo >= _AZ_BINS - 1:
            return [(0, len(self.order))]
        spans = [(lo, hi)] if lo >= 0 and hi < _AZ_BINS else [(lo % _AZ_BINS, _AZ_BINS - 1), (0, hi % _AZ_BINS)]
        return [(self.edges[a], self.edges[b + 1]) for a, b in spans]


def _cull(o: np.ndarray, d: np.ndarray, bound: tuple[np.ndarray, float], slack: float) -> np.ndarray:
    """Indices of the rays that can hit a bounding sphere."""
    w = bound[0][:, None] - o.reshape(3, -1)
    b = (d * w).sum(axis=0)
    ww = (w * w).sum(axis=0)
    r2 = (bound[1] + slack) ** 2
    return np.nonzero((ww - b * b <= r2) & ((b > 0) | (ww <= r2)))[0]


def _take(o: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return o[:, idx] if o.ndim == 2 else o[:, None]


@dataclass(frozen=True, eq=False)
class SyntheticScene:
    """The scene of a config; `trace` casts world rays (near obstacles follow the body `pose`)."""

    config: SceneConfig
    primitives: tuple[prim.Primitive, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'primitives', tuple(_build(self.config)))

    def trace(self, origins: np.ndarray, directions: np.ndarray, pose: Pose | None = None,
              footprint: float | np.ndarray = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Colour (N,3) float32 in [0,1] and hit distance (N,) float32 (inf: sky) of world rays.

        origins (3,) or (N,3), unit directions (N,3); footprint: angular sample spacing (rad),
        which sets the texture prefilter.
        """
        o = np.asarray(origins, np.float64)
        rgb, t = self._trace(o if o.ndim == 1 else np.ascontiguousarray(o.T),
                             np.ascontiguousarray(np.asarray(directions, np.float64).T), pose, footprint)
        return np.ascontiguousarray(rgb.T), t

    def _trace(self, o: np.ndarray, d: np.ndarray, pose: Pose | None,
               footprint: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`trace` on columns: o (3,) or (3,N), d (3,N) -> colour (3,N), distance (N,)."""
        n = d.shape[1]
        fp = np.broadcast_to(np.asarray(footprint, _F32), (n,))
        pose = pose or Pose()
        centre = o if o.ndim == 1 else o.mean(axis=1)
        slack = 0.0 if o.ndim == 1 else float(np.linalg.norm(o - centre[:, None], axis=0).max(initial=0))
        sectors = None
        if any(p.bound is not None and not p.attached for p in self.primitives):
            sectors = _Sectors(d, centre, slack)  # work in azimuth order, undone at the end
            d, fp = d[:, sectors.order], fp[sectors.order]
            o = _take(o, sectors.order) if o.ndim == 2 else o
        frames = {False: (o, d)}
        if any(p.attached for p in self.primitives):
            r, p = pose.R_world_body, pose.p_world_body
            frames[True] = (r.T @ (o - (p if o.ndim == 1 else p[:, None])), r.T @ d)

        best = np.full(n, np.inf)
        which = np.full(n, -1, np.int16)
        for k, primitive in enumerate(self.primitives):
            po, pd = frames[primitive.attached]
            if primitive.bound is not None and primitive.attached:
                idx = _cull(po, pd, primitive.bound, slack)
                t = primitive.hit(_take(po, idx), pd[:, idx])
                keep = t < best[idx]
                best[idx[keep]] = t[keep]
                which[idx[keep]] = k
                continue
            for a, b in sectors.runs(primitive.bound) if primitive.bound is not None else [(0, n)]:
                t = primitive.hit(po[:, a:b] if po.ndim == 2 else po, pd[:, a:b])
                closer = t < best[a:b]
                best[a:b][closer] = t[closer]
                which[a:b][closer] = k

        rgb = np.empty((3, n), _F32)
        order = np.argsort(which, kind='stable')
        edges = np.searchsorted(which[order], np.arange(-1, len(self.primitives) + 1))
        sky = order[:edges[1]]
        rgb[:, sky] = prim.sky(d[:, sky])
        for k, primitive in enumerate(self.primitives):
            sel = order[edges[k + 1]:edges[k + 2]]
            if sel.size:
                po, pd = frames[primitive.attached]
                ds, ts = pd[:, sel], best[sel]
                rgb[:, sel] = primitive.shade(_take(po, sel) + ts * ds, ds, ts, fp[sel])
        np.clip(rgb, 0, 1, out=rgb)
        if sectors is None:
            return rgb, best.astype(_F32)
        out_rgb, out_t = np.empty_like(rgb), np.empty(n, _F32)
        out_rgb[:, sectors.order], out_t[sectors.order] = rgb, best
        return out_rgb, out_t


def _build(cfg: SceneConfig) -> list[prim.Primitive]:
    rng = np.random.default_rng([cfg.seed, 20240])
    if cfg.kind == 'sphere':
        return [prim.Dome(rng, cfg.sphere_radius)]
    if cfg.kind in CLOSE_SCENE_KINDS:
        from openpano_ros.evaluation import scenes  # builds on this module's primitives
        return scenes.build(cfg, rng)
    h = cfg.ground_depth
    obstacles: list[prim.Primitive] = []
    if cfg.kind == 'near':
        for k, az in enumerate(np.radians(OVERLAP_AZIMUTHS_DEG)):
            dist = cfg.obstacle_distances[k]
            depth, half_w = obstacle_depth(dist), dist * np.tan(np.radians(14.0))
            axis, lateral = np.array([np.sin(az), 0, np.cos(az)]), np.array([np.cos(az), 0, -np.sin(az)])
            corners = [axis * a + lateral * b for a in (dist, dist + depth) for b in (-half_w, half_w)]
            lo, hi = np.min(corners, axis=0), np.max(corners, axis=0)
            lo[1], hi[1] = -dist * np.tan(np.radians(15.0)), h
            obstacles.append(prim.Box(np.round(lo, 9), np.round(hi, 9), prim.Patches(rng, 2 * half_w), attached=True))
    far = far_background(rng, cfg, pole_lateral=3.0 if cfg.kind == 'near' else 12.0)
    if obstacles:
        far = [p for p in far if not occludes(p, obstacles)]
    return [prim.Ground(rng, h)] + far + obstacles


def far_background(rng: np.random.Generator, cfg: SceneConfig, pole_lateral: float) -> list[prim.Primitive]:
    """Facades 20-60 m from the flight corridor, buildings beyond its ends, and poles
    `pole_lateral` to `pole_lateral` + 8 m from it."""
    h = cfg.ground_depth
    far: list[prim.Primitive] = []
    for side in (-1, 1):  # facades along the corridor, 20-60 m from it
        z = -60.0
        while z < cfg.extent + 60.0:
            hx, hz = rng.uniform(4, 12), rng.uniform(4, 10)
            far.append(_building(rng, side * (20 + hx + rng.uniform(0, 40 - 2 * hx)), z + hz, hx, hz, h))
            z += 2 * hz + rng.uniform(1, 8)
    for z_edge, sign in ((cfg.extent, 1), (0.0, -1)):  # ahead of the corridor's end and behind its start
        for x in rng.uniform(-30, 30, 3):
            hx, hz = rng.uniform(4, 10), rng.uniform(4, 8)
            far.append(_building(rng, x, z_edge + sign * (20 + hz + rng.uniform(0, 30)), hx, hz, h))
    for _ in range(int(cfg.extent / 4) + 6):
        x = rng.choice([-1, 1]) * rng.uniform(pole_lateral, pole_lateral + 8)
        far.append(prim.Pole(rng, x, rng.uniform(-15, cfg.extent + 15), rng.uniform(0.08, 0.25), -rng.uniform(2, 8), h))
    return far


def obstacle_depth(distance: float) -> float:
    """Thickness (m) of the near obstacle whose front face is `distance` from the body origin."""
    return max(0.3, 0.3 * distance)


def _building(rng, x, z, hx, hz, ground) -> prim.Box:
    return prim.Box([x - hx, ground - rng.uniform(6, 25), z - hz], [x + hx, ground, z + hz], prim.Windows(rng))


def occludes(primitive: prim.Primitive, obstacles: list[prim.Primitive]) -> bool:
    """True if `primitive` hides part of a near obstacle seen from the start pose."""
    for k, az in enumerate(OVERLAP_AZIMUTHS_DEG):
        th, ph = np.meshgrid(np.radians(az + np.arange(-16, 17, 2.0)), np.radians(np.arange(-14, 15, 2.0)))
        d = angles_to_rays(th.ravel(), ph.ravel()).T
        reach = obstacles[k].hit(np.zeros(3), d)
        if np.any(primitive.hit(np.zeros(3), d) < np.where(np.isfinite(reach), reach + 1.0, 0.0)):
            return True
    return False


# ---------------------------------------------------------------- trajectory

def trajectory(n_groups: int, rate_hz: float = 20.0, seed: int = 0, speed: float | None = None,
               yaw_amp_deg: float | None = None, yaw_period_s: float | None = None) -> list[Pose]:
    """Smooth forward flight along +z with sinusoidal yaw; from the seed unless given: speed
    2-4 m/s, yaw amplitude 4-10 degrees (its sign is always drawn), period 6-12 s.

    The yaw oscillates about zero so the path stays within ~1.5 m of the z axis.
    """
    rng = np.random.default_rng([seed, 7])
    speed = rng.uniform(2.0, 4.0) if speed is None else speed
    drawn_amp_deg = rng.uniform(4.0, 10.0)  # drawn in any case: the draws after it stay the same
    amp = np.radians(drawn_amp_deg if yaw_amp_deg is None else yaw_amp_deg) * rng.choice([-1, 1])
    drawn_period_s = rng.uniform(6.0, 12.0)
    omega = 2 * np.pi / (drawn_period_s if yaw_period_s is None else yaw_period_s)
    sub = 20
    t = np.arange(max(n_groups - 1, 0) * sub + 1) / (rate_hz * sub)
    yaw = amp * np.sin(omega * t)
    vel = speed * np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=1)
    pos = np.concatenate([np.zeros((1, 3)), np.cumsum((vel[1:] + vel[:-1]) / 2, axis=0) / (rate_hz * sub)])
    poses = []
    for k in range(n_groups):
        c, s = np.cos(yaw[k * sub]), np.sin(yaw[k * sub])
        poses.append(Pose(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), pos[k * sub].copy()))
    return poses


def scene_motion(kind: str) -> dict[str, float]:
    """`trajectory` keywords of a scene kind: the sphere only turns; the close scenes move as
    `evaluation.scenes.MOTIONS` says; the field scenes fly as the seed draws."""
    if kind == 'sphere':
        return {'speed': 0.0}
    if kind in CLOSE_SCENE_KINDS:
        from openpano_ros.evaluation import scenes
        return dict(scenes.MOTIONS[kind])
    return {}


# ---------------------------------------------------------------- rendering

@dataclass(frozen=True, eq=False)
class _CameraRays:
    index: np.ndarray  # sorted flat indices of the valid sub-samples in the (S*H, S*W) grid
    rays: np.ndarray  # (3, M) float32 unit rays in the camera frame
    footprint: np.ndarray  # (M,) float32 angular spacing of neighbouring sub-samples (rad)


_RAY_CACHE: dict[tuple, _CameraRays] = {}
_SHARED: dict = {}  # inputs of the band jobs (inherited by forked workers)


def _sub_coords(n: int) -> np.ndarray:
    return (np.arange(n * SUPERSAMPLE) + 0.5) / SUPERSAMPLE - 0.5


def _camera_rays(model: CameraModel) -> _CameraRays:
    key = (type(model).__name__, model.intrinsics.tobytes(), model.distortion.tobytes(),
           model.width, model.height, model.fov_deg)
    if key not in _RAY_CACHE:
        parts = _run(_unproject_rows, _bands(model.height, model.width), model=model)
        rays = np.concatenate([p[0] for p in parts])
        valid = np.concatenate([p[1] for p in parts])
        grid = np.where(valid[..., None], rays, np.nan)  # no spacing across the edge of the view
        du = np.linalg.norm(np.diff(grid, axis=1, append=grid[:, -2:-1]), axis=-1)
        dv = np.linalg.norm(np.diff(grid, axis=0, append=grid[-2:-1]), axis=-1)
        index = np.flatnonzero(valid).astype(np.int32)
        footprint = np.fmax(du, dv).ravel()[index]
        footprint[np.isnan(footprint)] = np.nanmedian(footprint)
        if len(_RAY_CACHE) >= 8:
            _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
        _RAY_CACHE[key] = _CameraRays(index, np.ascontiguousarray(rays.reshape(-1, 3)[index].T),
                                      footprint.astype(_F32))
    return _RAY_CACHE[key]


def _unproject_rows(job: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame rays (float32) and validity of the sub-samples of pixel rows r0..r1."""
    model, s = _SHARED['model'], SUPERSAMPLE
    us, vs = np.meshgrid(_sub_coords(model.width), _sub_coords(model.height)[job[0] * s:job[1] * s])
    rays, valid = model.unproject(np.stack([us, vs], axis=-1))
    return rays.astype(_F32), valid


def _box_filter(sub: np.ndarray, rows: int, width: int) -> np.ndarray:
    """(3, S*rows*S*width) sub-samples -> (rows, width, 3) pixel means."""
    s = SUPERSAMPLE
    grid = sub.reshape(3, rows, s, width, s)
    total = sum(grid[:, :, i, :, j] for i in range(s) for j in range(s))
    return np.moveaxis(total / (s * s), 0, -1)


def _view_band(job: tuple[int, int, int]) -> np.ndarray:
    """Pixel rows r0..r1 of camera i, linear colour with vignetting, (rows, W, 3) float32."""
    i, r0, r1 = job
    scene, pose, rig, photometric = (_SHARED[k] for k in ('scene', 'pose', 'rig', 'photometric'))
    cam = rig.cameras[i]
    cr = _camera_rays(cam.model)
    s, w = SUPERSAMPLE, cam.width
    a, b = np.searchsorted(cr.index, [r0 * s * s * w, r1 * s * s * w])
    rays = cr.rays[:, a:b]
    rotation = pose.R_world_body @ cam.T_cam_body[:3, :3].T
    origin = pose.R_world_body @ cam.center_body + pose.p_world_body
    rgb, _ = scene._trace(origin, rotation @ rays, pose, cr.footprint[a:b])
    if photometric.vignetting:
        theta = np.arccos(np.clip(rays[2], -1, 1)) / np.radians(cam.model.fov_deg / 2)
        rgb *= np.clip(1 - photometric.vignetting * theta ** 2, 0, 1)
    sub = np.zeros((3, (r1 - r0) * s * s * w), _F32)
    sub[:, cr.index[a:b] - r0 * s * s * w] = rgb
    return _box_filter(sub, r1 - r0, w)


def _erp_band(job: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """ERP rows r0..r1: colour (rows, W, 3) float32 and depth at pixel centres (rows, W)."""
    r0, r1 = job
    scene, pose, grid = (_SHARED[k] for k in ('scene', 'pose', 'grid'))
    s = SUPERSAMPLE
    spacing = max(2 * np.pi / grid.width, grid.vertical_span / (grid.height - 1)) / s
    u, v = np.meshgrid(_sub_coords(grid.width), _sub_coords(grid.height)[r0 * s:r1 * s])
    rays = angles_to_rays(*grid.angles(u, v)).reshape(-1, 3).T
    rgb, _ = scene._trace(pose.p_world_body, pose.R_world_body @ rays, pose, spacing)
    u, v = np.meshgrid(np.arange(grid.width), np.arange(r0, r1))
    rays = angles_to_rays(*grid.angles(u, v)).reshape(-1, 3).T
    _, depth = scene._trace(pose.p_world_body, pose.R_world_body @ rays, pose, spacing * s)
    return _box_filter(rgb, r1 - r0, grid.width), depth.reshape(r1 - r0, grid.width)


def _run(function, jobs: list, **shared) -> list:
    """Map band jobs over forked worker processes (inline when forking is not safe or useful)."""
    _SHARED.update(shared)
    try:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count() or 1
        workers = min(cpus, len(jobs))
        if workers > 1 and threading.active_count() == 1 and 'fork' in mp.get_all_start_methods():
            with ProcessPoolExecutor(workers, mp_context=mp.get_context('fork')) as pool:
                return list(pool.map(function, jobs))
        return [function(job) for job in jobs]
    finally:
        _SHARED.clear()


def _bands(rows: int, width: int) -> list[tuple[int, int]]:
    step = max(1, _BAND_RAYS // (width * SUPERSAMPLE ** 2))
    return [(r, min(r + step, rows)) for r in range(0, rows, step)]


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image * 255), 0, 255).astype(np.uint8)


def render_views(rig: Rig, scene: SyntheticScene, pose: Pose | None = None,
                 photometric: Photometric = Photometric(), frame: int = 0) -> list[np.ndarray]:
    """uint8 RGB (H, W, 3) image of every rig camera; black outside the field of view and the mask.

    The mask applies in the calibrated orientation; upside-down cameras are then turned by 180
    degrees. Noise is seeded by (scene seed, frame, camera index).
    """
    for cam in rig.cameras:
        _camera_rays(cam.model)  # computed once, before forking
    jobs = [(i, *band) for i, cam in enumerate(rig.cameras) for band in _bands(cam.height, cam.width)]
    bands = _run(_view_band, jobs, scene=scene, pose=pose or Pose(), rig=rig, photometric=photometric)
    images = []
    for i, cam in enumerate(rig.cameras):
        image = np.concatenate([b for job, b in zip(jobs, bands) if job[0] == i]) * photometric.gain(i)
        if photometric.noise_sigma:
            noise = np.random.default_rng([scene.config.seed, frame, i]).normal(0, photometric.noise_sigma, image.shape)
            image += (noise / 255).astype(_F32)
        image = _to_uint8(image)
        if cam.mask is not None:
            image[~cam.mask] = 0
        images.append(np.ascontiguousarray(image[::-1, ::-1]) if cam.upside_down else image)
    return images


def render_true_erp(scene: SyntheticScene, pose: Pose | None, grid: ErpGrid) -> tuple[np.ndarray, np.ndarray]:
    """True ERP from the body origin: uint8 RGB (H, W, 3) and depth (H, W) float32 at pixel centres."""
    bands = _run(_erp_band, _bands(grid.height, grid.width), scene=scene, pose=pose or Pose(), grid=grid)
    rgb = np.concatenate([b[0] for b in bands])
    return _to_uint8(rgb), np.concatenate([b[1] for b in bands])


# ---------------------------------------------------------------- cached sequences

def default_cache_dir() -> Path:
    """$OPENPANO_CACHE/synthetic, else ~/.cache/openpano_ros/synthetic."""
    root = os.environ.get('OPENPANO_CACHE')
    return (Path(root) if root else Path.home() / '.cache' / 'openpano_ros') / 'synthetic'


def sequence_key(rig: Rig, config: SceneConfig, photometric: Photometric, grid: ErpGrid | None,
                 rate_hz: float = 20.0) -> str:
    """Cache key of a sequence (its groups do not depend on its length)."""
    cameras = [[cam.model.intrinsics.tolist(), cam.model.distortion.tolist(), cam.width, cam.height,
                cam.model.fov_deg, np.round(cam.T_cam_body, 9).tolist(), cam.upside_down,
                None if cam.mask is None else hashlib.sha256(np.packbits(cam.mask)).hexdigest()]
               for cam in rig.cameras]
    data = dict(version=CACHE_VERSION, rig=rig.fingerprint, cameras=cameras, config=asdict(config),
                photometric=asdict(photometric), rate_hz=rate_hz,
                grid=None if grid is None else [grid.width, grid.height, grid.vertical_span])
    if config.kind in CLOSE_SCENE_KINDS:
        from openpano_ros.evaluation import scenes
        data['scenes_version'] = scenes.VERSION
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:20]


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(f'.{path.stem}.{os.getpid()}.tmp{path.suffix}')
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f'cannot write {tmp}')
    _atomic(path, write)


def _read_png(path: Path) -> np.ndarray | None:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.exists() else None
    return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _read_npy(path: Path) -> np.ndarray | None:
    try:
        return np.load(path)
    except (OSError, ValueError):
        return None


def load_or_render_sequence(rig: Rig, config: SceneConfig, n_groups: int,
                            photometric: Photometric = Photometric(), grid: ErpGrid | None = None,
                            cache_dir: str | Path | None = None, rate_hz: float = 20.0) -> list[SyntheticGroup]:
    """Groups 0..n-1 of the config's trajectory (with true ERP and depth if `grid`), cached on disk.

    Each group is stored as PNG files (and a .npy depth); missing or unreadable groups are rendered.
    """
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = root / sequence_key(rig, config, photometric, grid, rate_hz)
    folder.mkdir(parents=True, exist_ok=True)
    scene = None
    groups = []
    for k, pose in enumerate(trajectory(n_groups, rate_hz, config.seed, **scene_motion(config.kind))):
        cams = [folder / f'{k:05d}_cam{i}.png' for i in range(len(rig.cameras))]
        erp_path, depth_path = folder / f'{k:05d}_erp.png', folder / f'{k:05d}_depth.npy'
        images = [_read_png(p) for p in cams]
        erp = _read_png(erp_path) if grid is not None else None
        depth = _read_npy(depth_path) if grid is not None else None
        if any(im is None for im in images):
            scene = scene or SyntheticScene(config)
            images = render_views(rig, scene, pose, photometric, frame=k)
            for path, image in zip(cams, images):
                _write_png(path, image)
        if grid is not None and (erp is None or depth is None):
            scene = scene or SyntheticScene(config)
            erp, depth = render_true_erp(scene, pose, grid)
            _write_png(erp_path, erp)
            _atomic(depth_path, lambda tmp: np.save(tmp, depth))
        groups.append(SyntheticGroup(STAMP0_NS + round(k * 1e9 / rate_hz), images, index=k, pose=pose, erp=erp,
                                     depth=depth))
    return groups
