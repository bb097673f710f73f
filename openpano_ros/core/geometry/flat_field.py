"""A camera's measured lens fall-off (the camchain's per-camera `vignetting` key): a grey image
(8/16-bit or float) of a uniformly lit white surface at the calibration resolution, normalized to 1
at its brightest (a 5x5 mean, robust to a hot pixel)."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np


@dataclass(frozen=True, eq=False)
class FlatField:
    path: str
    falloff: np.ndarray  # V per calibration pixel, (H, W) float32 in [0, 1]

    def scaled(self, size: tuple[int, int]) -> FlatField:
        """Resampled to `size` (area means of the lit pixels: the dark outside of an image circle
        does not darken its rim)."""
        lit = (self.falloff > 0).astype(np.float32)
        means = [cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in (self.falloff, lit)]
        falloff = np.where(means[1] > 0, means[0] / np.maximum(means[1], 1e-6), 0)
        return replace(self, falloff=falloff.astype(np.float32))


def read_flat_field(path: Path, width: int, height: int) -> FlatField:
    """The flat field at `path`; ValueError (one line naming the file) when it cannot be used."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f'cannot read flat-field image {path}')
    if image.ndim != 2:
        raise ValueError(f'flat field {path} has {image.shape[2]} channels, must be a grey image')
    if image.shape != (height, width):
        raise ValueError(f'flat field {path} is {image.shape[1]}x{image.shape[0]}, resolution is {width}x{height}')
    image = image.astype(np.float32)
    if not np.isfinite(image).all() or image.min() < 0:
        raise ValueError(f'flat field {path} has negative or non-finite pixels')
    top = float(cv2.blur(image, (5, 5)).max())
    if top <= 0:
        raise ValueError(f'flat field {path} is all zero')
    return FlatField(str(path), np.minimum(image / np.float32(top), 1.0))
