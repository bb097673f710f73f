"""Rendered sequences cached on disk, one file per image, written atomically; the scene at each
group's time (moving primitives), each camera at its trigger time, and the `rig_body` kind's body
painted in."""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.rig import Rig
from openpano_ros.sim import scenes
from openpano_ros.sim.body import body_view, paint_body
from openpano_ros.sim.config import CLOSE_SCENE_KINDS, STAMP0_NS, Photometric, SceneConfig, SyntheticGroup
from openpano_ros.sim.renderer import render_true_erp, render_views
from openpano_ros.sim.tracer import SyntheticScene
from openpano_ros.sim.trajectory import camera_pose, scene_motion, trajectory

CACHE_VERSION = 1
# SceneConfig fields added after the key was made, and the values at which they are left out of it
_NEUTRAL = {'trigger_offsets_s': ()}


def default_cache_dir() -> Path:
    """$OPENPANO_CACHE/synthetic, else ~/.cache/openpano_ros/synthetic."""
    root = os.environ.get('OPENPANO_CACHE')
    return (Path(root) if root else Path.home() / '.cache' / 'openpano_ros') / 'synthetic'


def sequence_key(rig: Rig, config: SceneConfig, photometric: Photometric, grid: ErpGrid | None,
                 rate_hz: float = 20.0) -> str:
    """Cache key of a sequence (its groups do not depend on its length)."""
    cameras = [[cam.model.intrinsics.tolist(), cam.model.distortion.tolist(), cam.width, cam.height,
                cam.model.fov_deg, np.round(cam.T_cam_body, 9).tolist(), cam.upside_down,
                None if cam.mask is None else hashlib.sha256(np.packbits(cam.mask).tobytes()).hexdigest()]
               for cam in rig.cameras]
    config_data = {k: v for k, v in asdict(config).items() if k not in _NEUTRAL or v != _NEUTRAL[k]}
    data = dict(version=CACHE_VERSION, rig=rig.fingerprint, cameras=cameras, config=config_data,
                photometric=asdict(photometric), rate_hz=rate_hz,
                grid=None if grid is None else [grid.width, grid.height, grid.vertical_span])
    if config.kind in CLOSE_SCENE_KINDS:
        data['scenes_version'] = scenes.VERSION
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:20]


def paint_rig_body(rig: Rig, images: list[np.ndarray], photometric: Photometric, frame: int,
                   seed: int) -> list[np.ndarray]:
    """The `rig_body` scene's views: `sim.body`'s rig body painted into rendered views."""
    return [paint_body(image, body_view(cam, seed, i), cam, photometric.gain(i), frame, seed, i)
            for i, (image, cam) in enumerate(zip(images, rig.cameras))]


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(f'.{path.stem}.{os.getpid()}.tmp{path.suffix}')
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_png(path: Path, rgb: np.ndarray) -> None:
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f'cannot write {tmp}')
    _atomic(path, write)


def read_png(path: Path) -> np.ndarray | None:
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
    photometric = scenes.scene_photometric(config.kind, photometric)
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = root / sequence_key(rig, config, photometric, grid, rate_hz)
    folder.mkdir(parents=True, exist_ok=True)
    scene = None
    groups = []
    motion = scene_motion(config.kind)
    for k, pose in enumerate(trajectory(n_groups, rate_hz, config.seed, **motion)):
        cams = [folder / f'{k:05d}_cam{i}.png' for i in range(len(rig.cameras))]
        erp_path, depth_path = folder / f'{k:05d}_erp.png', folder / f'{k:05d}_depth.npy'
        loaded = [read_png(p) for p in cams]
        erp = read_png(erp_path) if grid is not None else None
        depth = _read_npy(depth_path) if grid is not None else None
        images = [im for im in loaded if im is not None]
        if len(images) < len(loaded):
            scene = scene or SyntheticScene(config)
            at = None
            if config.trigger_offsets_s or scene.moving:  # each camera at its own time
                times = [config.trigger_offset(i) for i in range(len(rig.cameras))]
                at = [(scene.at(k / rate_hz + dt), camera_pose(k, dt, rate_hz, config.seed, **motion))
                      for dt in times]
            images = render_views(rig, scene, pose, photometric, frame=k, at=at)
            if config.kind == 'rig_body':
                images = paint_rig_body(rig, images, photometric, k, config.seed)
            for path, image in zip(cams, images):
                write_png(path, image)
        if grid is not None and (erp is None or depth is None):
            scene = scene or SyntheticScene(config)
            erp, depth = render_true_erp(scene.at(k / rate_hz), pose, grid)
            write_png(erp_path, erp)
            _atomic(depth_path, lambda tmp, depth=depth: np.save(tmp, depth))
        groups.append(SyntheticGroup(STAMP0_NS + round(k * 1e9 / rate_hz), images, index=k, pose=pose, erp=erp,
                                     depth=depth))
    return groups
