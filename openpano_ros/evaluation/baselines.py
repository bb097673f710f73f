"""External stitching baselines at the same composition interface (paper Sec. V-F, Table 7).

Every baseline receives the same calibrated 30 m ERP layers as the onboard pipeline (each
camera's `bank.base(i)` warp and validity mask) with the same exposure gains applied, so only
seam selection and composition differ:

- `cv_feather`: OpenCV `cv2.detail.FeatherBlender`, no seam search (the valid masks as given);
- `cv_dp_multiband`: `cv2.detail.DpSeamFinder('COLOR')` + `cv2.detail.MultiBandBlender`;
- `cv_graphcut_multiband`: `cv2.detail.GraphCutSeamFinder('COST_COLOR')` + MultiBandBlender;
- `enblend`: the `enblend` program (Debian package `enblend`), run as a subprocess on TIFF layers
  with alpha; unavailable (skipped, with a note) when it is not installed.

Blender settings follow OpenCV's `stitching_detailed` defaults: blend width = 5 % of
sqrt(canvas area), multi-band levels = ceil(log2(width)) - 1, feather sharpness = 1 / width.

Horizontal wrap: OpenCV's composers know nothing of the 360-degree wrap, so every layer is placed
on the full ERP canvas (corner (0, 0), size W x H) after rolling the canvas so that the wrap
column falls in the middle of the widest gap between overlap centres (a camera centre, where
no two cameras overlap); the result is rolled back. A camera cut by the wrap is two pieces of one
mask, which the seam finders and blenders handle. enblend gets the same rolled canvas and
`--wrap=horizontal`.

`last_seams` gives, per overlap, the seam path inside the overlap's band: for mask-based
baselines the column per row where ownership passes from the left to the right camera; for
enblend (whose masks are internal) the split that best assigns the output's band pixels to the
nearer of the two layers (`seam_from_output`).
"""
from __future__ import annotations

import math
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.formation.render.gains import apply_gains
from openpano_ros.core.formation.render.seams import SeamPath, straight_seams
from openpano_ros.core.geometry.erp import band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import ProjectionBank

SEAM_BAND_PX = 150.0  # half-window (at W = 1280) searched for the seam of a composite: the whole overlap
ENBLEND_TIMEOUT_S = 120.0


class BaselineUnavailable(RuntimeError):
    """The baseline cannot run here (e.g. the external program is not installed)."""


def wrap_shift(bank: ProjectionBank) -> int:
    """Columns to roll left so that the ERP wrap falls in the widest gap between overlap centres."""
    width = bank.grid.width
    centres = sorted(o.centre_column % width for o in bank.overlaps)
    if not centres:
        return 0
    gaps = [((centres[(k + 1) % len(centres)] - c) % width or width, c) for k, c in enumerate(centres)]
    gap, start = max(gaps)
    return int(round(start + gap / 2)) % width


def blend_width(width: int, height: int, strength: float = 5.0) -> float:
    return math.sqrt(width * height) * strength / 100.0


def masks_to_seams(masks: Sequence[np.ndarray], bank: ProjectionBank,
                   half_width_px: float = SEAM_BAND_PX) -> dict[int, SeamPath]:
    """Per overlap: per row, the band column where ownership passes from left to right camera."""
    height, width = bank.grid.shape
    half = scaled_px(half_width_px, width)
    seams = {}
    for overlap in bank.overlaps:
        cols = band_columns(overlap.centre_column, half, width)
        owned = masks[overlap.left][:, cols] > 0
        count = np.clip(owned.sum(axis=1), 0, len(cols) - 1)
        seams[overlap.index] = SeamPath(cols[count].astype(np.int32), 0, 0.0)
    return seams


def seam_from_output(output: np.ndarray, warped: Sequence[np.ndarray], bank: ProjectionBank,
                     half_width_px: float = SEAM_BAND_PX) -> dict[int, SeamPath]:
    """Seam per row of a black-box composite: the split s minimizing how many band pixels left
    of s are closer to the right layer plus pixels right of s closer to the left layer."""
    height, width = bank.grid.shape
    half = scaled_px(half_width_px, width)
    out = output.astype(np.int16)
    seams = {}
    for overlap in bank.overlaps:
        cols = band_columns(overlap.centre_column, half, width)
        band = out[:, cols]
        d_left = np.abs(band - warped[overlap.left][:, cols].astype(np.int16)).sum(-1)
        d_right = np.abs(band - warped[overlap.right][:, cols].astype(np.int16)).sum(-1)
        d = cv2.blur((d_left - d_right).astype(np.float32), (5, 1))
        closer_right = np.concatenate([np.zeros((height, 1)), np.cumsum(d > 0, axis=1)], axis=1)
        closer_left = np.concatenate([np.cumsum((d < 0)[:, ::-1], axis=1)[:, ::-1], np.zeros((height, 1))], axis=1)
        split = np.argmin(closer_right + closer_left, axis=1)
        seams[overlap.index] = SeamPath(cols[np.clip(split, 0, len(cols) - 1)].astype(np.int32), 0, 0.0)
    return seams


class CalibratedLayers:
    """The shared input of every baseline: 30 m warps, validity masks, exposure gains applied."""

    def __init__(self, bank: ProjectionBank) -> None:
        self.bank = bank
        self.layers = [bank.base(i) for i in range(len(bank.rig))]
        self.masks = [layer.valid.astype(np.uint8) * 255 for layer in self.layers]
        self.shift = wrap_shift(bank)

    def warp(self, images: Sequence[np.ndarray], gains: np.ndarray | None = None) -> list[np.ndarray]:
        warped = [layer.warp(image) for layer, image in zip(self.layers, images)]
        if gains is not None:
            apply_gains(warped, np.asarray(gains))
        return warped

    def roll(self, image: np.ndarray) -> np.ndarray:
        return np.roll(image, -self.shift, axis=1) if self.shift else image

    def unroll(self, image: np.ndarray) -> np.ndarray:
        return np.roll(image, self.shift, axis=1) if self.shift else image


class Baseline:
    """One external composition method: `render(images, gains) -> ERP` with the metrics' views
    `layers`, `last_warped` and `last_seams` (as the formations)."""

    name = 'baseline'
    label = 'baseline'

    def __init__(self, bank: ProjectionBank) -> None:
        self.bank = bank
        self.input = CalibratedLayers(bank)
        self.layers = self.input.layers
        self.last_warped: list[np.ndarray] = []
        self.last_seams: dict[int, SeamPath] = {}
        self.last_seconds = float('nan')

    def compose(self, warped: list[np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def render(self, images: Sequence[np.ndarray], gains: np.ndarray | None = None) -> np.ndarray:
        start = time.perf_counter()
        warped = self.input.warp(images, gains)
        self.last_warped = warped
        erp = self.compose(warped)
        self.last_seconds = time.perf_counter() - start
        return erp

    def close(self) -> None:
        """Free what the baseline holds outside the process's memory (nothing by default)."""


class OpenCvBaseline(Baseline):
    """`cv2.detail` seam finder (None, 'dp', 'graphcut') and blender ('feather', 'multiband')."""

    def __init__(self, bank: ProjectionBank, seam: str | None, blender: str, name: str, label: str) -> None:
        super().__init__(bank)
        if seam not in (None, 'dp', 'graphcut') or blender not in ('feather', 'multiband'):
            raise ValueError(f'unknown OpenCV baseline {seam!r} + {blender!r}')
        self.seam, self.blender, self.name, self.label = seam, blender, name, label
        height, width = bank.grid.shape
        self.blend_width = blend_width(width, height)
        self.last_masks: list[np.ndarray] = []

    def _find_seams(self, rolled: list[np.ndarray], masks: list[np.ndarray]) -> list[np.ndarray]:
        if self.seam is None:
            return masks
        finder = (cv2.detail.DpSeamFinder('COLOR') if self.seam == 'dp'
                  else cv2.detail.GraphCutSeamFinder('COST_COLOR'))
        corners = [(0, 0)] * len(rolled)
        # cv2's stubs miss UMat(ndarray) and blend(None, None) (OpenCV allocates the outputs)
        umasks = [cv2.UMat(m) for m in masks]  # pyright: ignore[reportCallIssue, reportArgumentType]
        found = finder.find([cv2.UMat(im.astype(np.float32))  # pyright: ignore[reportCallIssue, reportArgumentType]
                             for im in rolled], corners, umasks)
        result = found if found is not None else umasks
        return [np.ascontiguousarray(cv2.UMat.get(m) if isinstance(m, cv2.UMat) else m) for m in result]

    def _blender(self):
        height, width = self.bank.grid.shape
        if self.blender == 'feather':
            blender = cv2.detail.FeatherBlender(1.0 / self.blend_width)
        else:
            bands = max(1, int(math.ceil(math.log2(self.blend_width)) - 1))
            blender = cv2.detail.MultiBandBlender(0, bands)
        blender.prepare((0, 0, width, height))
        return blender

    def compose(self, warped: list[np.ndarray]) -> np.ndarray:
        rolled = [self.input.roll(im) for im in warped]
        masks = [self.input.roll(m) for m in self.input.masks]
        seam_masks = self._find_seams(rolled, masks)
        blender = self._blender()
        for image, mask in zip(rolled, seam_masks):
            blender.feed(image.astype(np.int16), mask, (0, 0))
        result, _ = blender.blend(None, None)  # pyright: ignore[reportCallIssue, reportArgumentType]  # cv2 stubs: None
        erp = self.input.unroll(np.clip(result, 0, 255).astype(np.uint8))
        self.last_masks = [self.input.unroll(m) for m in seam_masks]
        if self.seam is None:
            self.last_seams = straight_seams(self.bank.overlaps, *self.bank.grid.shape)
        else:
            self.last_seams = masks_to_seams(self.last_masks, self.bank)
        return erp


class EnblendBaseline(Baseline):
    """enblend (seam + multi-resolution blend) as a subprocess on TIFF layers with alpha."""

    name, label = 'enblend', 'enblend seam + multi-resolution blend'

    def __init__(self, bank: ProjectionBank, executable: str | None = None,
                 timeout_s: float = ENBLEND_TIMEOUT_S) -> None:
        super().__init__(bank)
        self.executable = executable or shutil.which('enblend')
        if self.executable is None:
            raise BaselineUnavailable('enblend is not installed (Debian/Ubuntu: apt-get install enblend)')
        self.timeout_s = timeout_s
        self._tmp = tempfile.TemporaryDirectory(prefix='openpano_enblend_')

    def compose(self, warped: list[np.ndarray]) -> np.ndarray:
        folder = Path(self._tmp.name)
        paths = []
        for k, (image, mask) in enumerate(zip(warped, self.input.masks)):
            bgra = cv2.cvtColor(self.input.roll(image), cv2.COLOR_RGB2BGRA)
            bgra[..., 3] = self.input.roll(mask)
            path = folder / f'layer{k}.tif'
            if not cv2.imwrite(str(path), bgra):
                raise OSError(f'cannot write {path}')
            paths.append(str(path))
        out = folder / 'out.tif'
        out.unlink(missing_ok=True)
        cmd = [self.executable, '--wrap=horizontal', '--compression=none', '-o', str(out), *paths]
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=self.timeout_s)
        except subprocess.TimeoutExpired as exc:
            raise RuntimeError(f'enblend timed out after {self.timeout_s:g} s') from exc
        if done.returncode != 0 or not out.exists():
            raise RuntimeError(f'enblend failed ({done.returncode}): {done.stderr.strip()[-300:]}')
        result = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
        if result is None:
            raise RuntimeError(f'cannot read enblend output {out}')
        if result.dtype != np.uint8:
            result = np.clip(result / 257.0 if result.dtype == np.uint16 else result, 0, 255).astype(np.uint8)
        rgb = cv2.cvtColor(result[..., :3], cv2.COLOR_BGR2RGB)
        erp = self.input.unroll(rgb)
        self.last_seams = seam_from_output(erp, warped, self.bank)
        return np.ascontiguousarray(erp)

    def close(self) -> None:
        self._tmp.cleanup()


BaselineFactory = Callable[[ProjectionBank], Baseline]

BASELINES: dict[str, BaselineFactory] = {
    'cv_feather': lambda bank: OpenCvBaseline(bank, None, 'feather', 'cv_feather', 'Feather only (OpenCV)'),
    'cv_dp_multiband': lambda bank: OpenCvBaseline(bank, 'dp', 'multiband', 'cv_dp_multiband',
                                                   'DP seam + multi-band (OpenCV)'),
    'cv_graphcut_multiband': lambda bank: OpenCvBaseline(bank, 'graphcut', 'multiband', 'cv_graphcut_multiband',
                                                         'Graph-cut seam + multi-band (OpenCV)'),
    'enblend': EnblendBaseline,
}

LABELS = {'cv_feather': 'Feather only (OpenCV)', 'cv_dp_multiband': 'DP seam + multi-band (OpenCV)',
          'cv_graphcut_multiband': 'Graph-cut seam + multi-band (OpenCV)',
          'enblend': 'enblend seam + multi-resolution blend'}


def make_baseline(name: str, bank: ProjectionBank) -> Baseline:
    """Build a named baseline; ValueError for unknown names, BaselineUnavailable if it cannot run."""
    try:
        factory = BASELINES[name]
    except KeyError:
        raise ValueError(f'unknown baseline {name!r} (known: {", ".join(BASELINES)})') from None
    return factory(bank)
