"""Rendering a scene into the fisheye views of any rig and into the true ERP, over forked worker
processes; every ray carries its angular footprint (the texture prefilter)."""
from __future__ import annotations

import multiprocessing as mp
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from openpano_ros.core.geometry.camera_models import CameraModel
from openpano_ros.core.geometry.erp import ErpGrid, angles_to_rays
from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.sim.config import Photometric
from openpano_ros.sim.tracer import SyntheticScene

SUPERSAMPLE = 2
_BAND_RAYS = 1 << 18  # sub-sample rays per worker job
_F32 = np.float32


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
    return np.moveaxis(np.asarray(total / (s * s)), 0, -1)


def _view_band(job: tuple[int, int, int]) -> np.ndarray:
    """Pixel rows r0..r1 of camera i, linear colour with vignetting, (rows, W, 3) float32."""
    i, r0, r1 = job
    scene, pose, rig, photometric = (_SHARED[k] for k in ('scene', 'pose', 'rig', 'photometric'))
    if _SHARED['at'] is not None:
        scene, pose = _SHARED['at'][i]
    cam = rig.cameras[i]
    cr = _camera_rays(cam.model)
    s, w = SUPERSAMPLE, cam.width
    a, b = np.searchsorted(cr.index, [r0 * s * s * w, r1 * s * s * w])
    rays = cr.rays[:, a:b]
    rotation = pose.R_world_body @ cam.T_cam_body[:3, :3].T
    origin = pose.R_world_body @ cam.center_body + pose.p_world_body
    rgb, _ = scene.trace_columns(origin, rotation @ rays, pose, cr.footprint[a:b])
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
    rgb, _ = scene.trace_columns(pose.p_world_body, pose.R_world_body @ rays, pose, spacing)
    u, v = np.meshgrid(np.arange(grid.width), np.arange(r0, r1))
    rays = angles_to_rays(*grid.angles(u, v)).reshape(-1, 3).T
    _, depth = scene.trace_columns(pose.p_world_body, pose.R_world_body @ rays, pose, spacing * s)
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
                 photometric: Photometric = Photometric(), frame: int = 0,
                 at: Sequence[tuple[SyntheticScene, Pose]] | None = None) -> list[np.ndarray]:
    """uint8 RGB (H, W, 3) image of every rig camera; black outside the field of view and the mask.

    `at`: per camera, the scene and pose it is exposed at (cameras triggered at different times;
    `SyntheticScene.at`, `trajectory.camera_pose`) instead of `scene` and `pose`. The mask applies in
    the calibrated orientation; upside-down cameras are then turned by 180 degrees. Noise is seeded
    by (scene seed, frame, camera index).
    """
    for cam in rig.cameras:
        _camera_rays(cam.model)  # computed once, before forking
    jobs = [(i, *band) for i, cam in enumerate(rig.cameras) for band in _bands(cam.height, cam.width)]
    bands = _run(_view_band, jobs, scene=scene, pose=pose or Pose(), rig=rig, photometric=photometric, at=at)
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
