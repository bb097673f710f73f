"""What a synthetic sequence is made of: scene kinds and their configuration, photometry, groups.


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
  bands, built in `sim.scenes` from the primitives here (with their own motions).
- `specular`, `blank_walls`, `walkers`, `exposure`, `rig_body`: what real images have and the
  scenes above do not (a shiny floor, untextured walls, people moving while the cameras are
  triggered at different times, per-camera exposure and white balance, the rig's body in view),
  also built in `sim.scenes`.

Trigger offsets: camera i of a group is exposed `trigger_offsets_s[i % n]` after the group's
nominal stamp (the rig and the moving objects where they are then); the group's stamp, pose,
true ERP and true depth are those of the nominal time.

Textures are band-limited: each ray carries its angular sample spacing ("footprint") and the
procedural texture is prefiltered with a Gaussian of the footprint's size at the hit.
Rendering supersamples SUPERSAMPLE x SUPERSAMPLE rays per pixel with a box filter.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from openpano_ros.core.pipeline.group import Group

CLOSE_SCENE_KINDS = ('indoor', 'low_flight', 'poles', 'moving',  # built by sim.scenes
                     'specular', 'blank_walls', 'walkers', 'exposure', 'rig_body')
SCENE_KINDS = ('far', 'near', 'sphere') + CLOSE_SCENE_KINDS
OVERLAP_AZIMUTHS_DEG = (0.0, 90.0, 180.0, -90.0)  # overlaps cam0-1, cam1-2, cam2-3, cam3-0
NEAR_DISTANCES = (1.5, 3.0, 8.0, 25.0)
STAMP0_NS = 1_700_000_000_000_000_000
WALKERS_TRIGGER_OFFSETS_S = (0.0, 0.005, 0.015, 0.020)  # neighbouring cameras 5-20 ms apart


@dataclass(frozen=True)
class SceneConfig:
    """What to build; `obstacle_distances` per overlap (0-1, 1-2, 2-3, 3-0) or one for all."""

    kind: str = 'near'
    seed: int = 0
    obstacle_distances: tuple[float, float, float, float] | float = NEAR_DISTANCES
    sphere_radius: float = 4.0
    ground_depth: float = 4.0  # flight height above the ground plane (m)
    extent: float = 60.0  # length (m) of the flight corridor along +z that the scene covers
    # fields below were added later: at their neutral values (sim.cache) they are left out of the cache key
    # per camera (cycled), after the nominal stamp; () all 0; None: the kind's (`walkers`: 0, 5, 15, 20 ms)
    trigger_offsets_s: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind not in SCENE_KINDS:
            raise ValueError(f'kind must be one of {SCENE_KINDS}, got {self.kind!r}')
        dist = self.obstacle_distances
        dist = tuple(float(d) for d in dist) if isinstance(dist, Iterable) else (float(dist),) * 4
        if len(dist) != 4 or min(dist) <= 0:
            raise ValueError(f'obstacle_distances: need 4 positive values, got {dist}')
        object.__setattr__(self, 'obstacle_distances', dist)
        offsets = self.trigger_offsets_s
        if offsets is None:
            offsets = WALKERS_TRIGGER_OFFSETS_S if self.kind == 'walkers' else ()
        object.__setattr__(self, 'trigger_offsets_s', tuple(float(t) for t in offsets))

    @property
    def distances(self) -> tuple[float, ...]:
        """The 4 obstacle distances (`obstacle_distances` as `__post_init__` normalized it)."""
        dist = self.obstacle_distances
        return dist if isinstance(dist, tuple) else (dist,) * 4

    def trigger_offset(self, index: int) -> float:
        """Seconds between the nominal stamp and camera `index`'s exposure."""
        offsets = self.trigger_offsets_s
        return offsets[index % len(offsets)] if offsets else 0.0


@dataclass(frozen=True)
class Photometric:
    """Per-camera gains, vignetting strength, noise (8-bit units).

    `gains[i]` multiplies camera i's linear image: a scalar is an exposure difference, an RGB
    triple (r, g, b) an exposure and white-balance difference (`EXPOSURE_PHOTOMETRIC`); empty = 1.
    """

    gains: tuple[float | tuple[float, float, float], ...] = ()
    vignetting: float = 0.0  # brightness at the edge of the field of view is 1 - vignetting
    noise_sigma: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, 'gains', tuple(tuple(map(float, g)) if isinstance(g, Iterable) else float(g)
                                                for g in self.gains))

    def gain(self, index: int) -> np.ndarray:
        """RGB multiplier of camera `index`."""
        return np.broadcast_to(np.asarray(self.gains[index] if self.gains else 1.0, np.float32), (3,))


# field-like photometry: unequal colour gains, fisheye vignetting and sensor noise
FIELD_PHOTOMETRIC = Photometric(gains=((1.0, 1.0, 1.0), (0.85, 0.9, 0.95), (1.1, 1.06, 1.0),
                                       (0.92, 0.97, 0.88)), vignetting=0.35, noise_sigma=1.5)
# auto exposure and auto white balance per camera, as unsynchronized consumer cameras deliver them:
# exposure steps up to ~0.5 stop and colour casts up to ~30 % between neighbours (the `exposure` scene)
EXPOSURE_PHOTOMETRIC = Photometric(gains=((1.0, 1.0, 1.0), (0.74, 0.78, 0.92), (1.22, 1.12, 0.94),
                                          (0.88, 1.0, 1.18)))
PHOTOMETRY = {'field': FIELD_PHOTOMETRIC, 'exposure': EXPOSURE_PHOTOMETRIC,
              'none': Photometric()}  # by name (CLI and node parameters)


@dataclass(eq=False)
class SyntheticGroup(Group):
    """A group of a synthetic sequence (`index` its place in it) with its ground truth: the rig's
    pose (`pose`), and with a grid the true ERP and true depth along each ERP ray."""

    stamp_ns: int  # a rendered group has its stamp and every camera's image
    images: Sequence[np.ndarray]
    erp: np.ndarray | None = None
    depth: np.ndarray | None = None


# hit(o, d): o (3,) or (3, n), d (3, n) -> ray length (n,), inf on a miss
# shade(p, d, t, footprint): hit points (3, n) -> colour (3, n) float32
