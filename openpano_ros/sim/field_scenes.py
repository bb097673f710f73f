"""The field scenes `far` and `near`: ground, facades, buildings and poles, and the near obstacles."""
from __future__ import annotations

import numpy as np

from openpano_ros.core.geometry.erp import angles_to_rays
from openpano_ros.sim import primitives as prim
from openpano_ros.sim.config import OVERLAP_AZIMUTHS_DEG, SceneConfig


def build_field_scene(cfg: SceneConfig, rng: np.random.Generator) -> list[prim.Primitive]:
    """The primitives of a `far` or `near` config."""
    h = cfg.ground_depth
    obstacles: list[prim.Primitive] = []
    if cfg.kind == 'near':
        for k, az in enumerate(np.radians(OVERLAP_AZIMUTHS_DEG)):
            dist = cfg.distances[k]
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
