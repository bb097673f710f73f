"""Sequences of the rig's own body in view (`sim.body`) for the mask maker, with the true body masks.

`rig_body_sequence` renders the scene as pairs of consecutive 20 Hz frames `spacing_s` apart (the
background views are cached with `load_or_render_sequence`'s own files), paints the body with a
per-frame exposure gain and sensor noise, and returns the groups with the true body masks.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openpano_ros.core.geometry.rig import Rig
from openpano_ros.sim.body import body_view, paint_body
from openpano_ros.sim.cache import default_cache_dir, read_png, sequence_key, write_png
from openpano_ros.sim.config import FIELD_PHOTOMETRIC, STAMP0_NS, Photometric, SyntheticGroup
from openpano_ros.sim.renderer import render_views
from openpano_ros.sim.scenes import scene_config
from openpano_ros.sim.tracer import SyntheticScene
from openpano_ros.sim.trajectory import scene_motion, trajectory

RATE_HZ = 20.0


@dataclass(frozen=True, eq=False)
class RigBodySequence:
    """Groups (pairs of consecutive frames, delivered orientation) and each camera's true body mask
    (calibrated orientation, as a camchain `mask` is read)."""

    groups: list[SyntheticGroup]
    truth: list[np.ndarray]


def rig_body_sequence(rig: Rig, kind: str = 'low_flight', pairs: int = 8, spacing_s: float = 1.0, seed: int = 0,
                      still: bool = False, cache_dir: str | Path | None = None) -> RigBodySequence:
    """`pairs` pairs of consecutive 20 Hz frames, the pairs `spacing_s` apart along the scene kind's
    flight, with the rig's body painted in (`still`: the rig hovers at the start pose throughout)."""
    config = scene_config(kind, seed)
    photometric = Photometric(gains=tuple(FIELD_PHOTOMETRIC.gains[i % len(FIELD_PHOTOMETRIC.gains)]
                                          for i in range(len(rig))), vignetting=FIELD_PHOTOMETRIC.vignetting)
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = root / sequence_key(rig, config, photometric, None, RATE_HZ)
    folder.mkdir(parents=True, exist_ok=True)
    frames = [round(j * spacing_s * RATE_HZ) + d for j in range(pairs) for d in (0, 1)]
    poses = trajectory(frames[-1] + 1, RATE_HZ, config.seed, **scene_motion(kind))
    views = [body_view(cam, seed, i) for i, cam in enumerate(rig.cameras)]
    scene, groups = None, []
    for n, k in enumerate(frames):
        shown = 0 if still else k
        paths = [folder / f'{shown:05d}_cam{i}.png' for i in range(len(rig))]
        loaded = [read_png(p) for p in paths]
        if any(im is None for im in loaded):
            scene = scene or SyntheticScene(config)
            images = render_views(rig, scene, poses[shown], photometric, frame=shown)
            for path, image in zip(paths, images):
                write_png(path, image)
        else:
            images = [im for im in loaded if im is not None]
        painted = [paint_body(image, view, cam, photometric.gain(i), k, seed, i)
                   for i, (image, view, cam) in enumerate(zip(images, views, rig.cameras))]
        groups.append(SyntheticGroup(STAMP0_NS + round(k * 1e9 / RATE_HZ), painted, index=n, pose=poses[shown]))
    return RigBodySequence(groups, [view.truth for view in views])
