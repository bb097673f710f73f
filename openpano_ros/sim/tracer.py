"""Ray casting of a scene: world rays -> colour and hit distance (near obstacles follow the body pose,
reflective surfaces mix in one mirrored bounce, moving primitives are placed by `SyntheticScene.at`)."""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.sim import primitives as prim
from openpano_ros.sim import scenes
from openpano_ros.sim.config import CLOSE_SCENE_KINDS, SceneConfig
from openpano_ros.sim.field_scenes import build_field_scene

_AZ_BINS = 720
_F32 = np.float32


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
        return [(int(self.edges[a]), int(self.edges[b + 1])) for a, b in spans]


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
        object.__setattr__(self, 'primitives', tuple(build_scene(self.config)))

    @property
    def moving(self) -> bool:
        """True if some of its primitives move (people): `at` places them."""
        return any(p.moving for p in self.primitives)

    def at(self, time_s: float) -> SyntheticScene:
        """The scene at scene time `time_s` (its moving primitives moved; itself if none move).
        A scene as built is the scene at time 0."""
        if not self.moving:
            return self
        scene = copy.copy(self)
        object.__setattr__(scene, 'primitives', tuple(p.at(time_s) if p.moving else p for p in self.primitives))
        return scene

    def trace(self, origins: np.ndarray, directions: np.ndarray, pose: Pose | None = None,
              footprint: float | np.ndarray = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Colour (N,3) float32 in [0,1] and hit distance (N,) float32 (inf: sky) of world rays.

        origins (3,) or (N,3), unit directions (N,3); footprint: angular sample spacing (rad),
        which sets the texture prefilter.
        """
        o = np.asarray(origins, np.float64)
        rgb, t = self.trace_columns(o if o.ndim == 1 else np.ascontiguousarray(o.T),
                             np.ascontiguousarray(np.asarray(directions, np.float64).T), pose, footprint)
        return np.ascontiguousarray(rgb.T), t

    def trace_columns(self, o: np.ndarray, d: np.ndarray, pose: Pose | None,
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
            # a bound here means not attached, and then sectors exist
            runs = sectors.runs(primitive.bound) if primitive.bound is not None and sectors is not None else [(0, n)]
            for a, b in runs:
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
                if primitive.reflective:  # one bounce, in the world frame
                    points = _take(po, sel) + ts * ds
                    mirrored, weight = primitive.reflect(points, ds)
                    seen, _ = self.trace_columns(points, mirrored, pose, fp[sel])
                    rgb[:, sel] += (seen - rgb[:, sel]) * weight
        np.clip(rgb, 0, 1, out=rgb)
        if sectors is None:
            return rgb, best.astype(_F32)
        out_rgb, out_t = np.empty_like(rgb), np.empty(n, _F32)
        out_rgb[:, sectors.order], out_t[sectors.order] = rgb, best
        return out_rgb, out_t


def build_scene(cfg: SceneConfig) -> list[prim.Primitive]:
    """The primitives of a config's scene (seeded)."""
    rng = np.random.default_rng([cfg.seed, 20240])
    if cfg.kind == 'sphere':
        return [prim.Dome(rng, cfg.sphere_radius)]
    if cfg.kind in CLOSE_SCENE_KINDS:
        return scenes.build(cfg, rng)
    return build_field_scene(cfg, rng)
