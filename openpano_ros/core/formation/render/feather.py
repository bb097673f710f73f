"""Fixed Feather ERP: every camera's 30 m layer combined by normalized confidence weights.

The per-group path is four fixed-point `cv2.remap` calls and a fixed-point weighted sum
(weights quantized to 1/255), all in OpenCV: no per-pixel Python work.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, ProjectionBank

WEIGHT_ONE = 255  # fixed-point unit of the blend weights (uint8)


def normalized_weights(weights: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Weights divided by their sum where any is positive (sum exactly 1 there, 0 elsewhere)."""
    total = np.sum(weights, axis=0)
    scale = np.divide(1.0, total, out=np.zeros_like(total), where=total > 0)
    return [w * scale for w in weights]


def quantize_weights(weights: Sequence[np.ndarray]) -> list[np.ndarray]:
    """uint8 weights that sum to exactly WEIGHT_ONE wherever the float weights sum to 1."""
    cumulative = np.rint(np.cumsum(np.asarray(weights, dtype=np.float64), axis=0) * WEIGHT_ONE)
    return [step.astype(np.uint8) for step in np.diff(cumulative, axis=0, prepend=0)]


class WeightedSum:
    """sum_i w_i * image_i for uint8 images and per-pixel weights quantized to 1/255.

    `cv2.accumulateProduct` into a kept float32 buffer (fresh multi-megabyte buffers cost page
    faults), so one instance serves one thread.
    """

    def __init__(self, weights: Sequence[np.ndarray]) -> None:
        self._by_channels: dict[int, list[np.ndarray]] = {1: quantize_weights(weights)}
        self._accumulators: dict[tuple[int, ...], np.ndarray] = {}

    def _weights(self, channels: int) -> list[np.ndarray]:
        if channels not in self._by_channels:
            self._by_channels[channels] = [cv2.merge([w] * channels) for w in self._by_channels[1]]
        return self._by_channels[channels]

    def __call__(self, layers: Sequence[np.ndarray]) -> np.ndarray:
        shape = layers[0].shape
        weights = self._weights(1 if len(shape) == 2 else shape[2])
        total = self._accumulators.setdefault(shape, np.empty(shape, np.float32))
        total.fill(0.0)
        for layer, weight in zip(layers, weights):
            cv2.accumulateProduct(layer, weight, total)
        return cv2.convertScaleAbs(total, alpha=1.0 / WEIGHT_ONE)


class FixedFeather:
    """Renders one group onto the ERP from the base (30 m) layers of `cameras` (default: all),
    the confidence weights normalized over those cameras; images are given for them only."""

    def __init__(self, bank: ProjectionBank, radius: float = BASE_RADIUS_M,
                 cameras: Sequence[int] | None = None) -> None:
        cameras = range(len(bank.rig)) if cameras is None else cameras
        self.layers = [bank.layer(i, radius) for i in cameras]
        self.weights = normalized_weights([layer.weight for layer in self.layers])
        self._sum = WeightedSum(self.weights)
        self._warped: dict[tuple[int, ...], list[np.ndarray]] = {}

    def warp_all(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        """All layers of one group, in reused buffers (valid until the next call)."""
        if len(images) != len(self.layers):
            raise ValueError(f'expected {len(self.layers)} images, got {len(images)}')
        shape = self.layers[0].valid.shape + images[0].shape[2:]
        buffers = self._warped.setdefault(shape, [np.empty(shape, np.uint8) for _ in self.layers])
        for layer, image, out in zip(self.layers, images, buffers):
            layer.warp(image, dst=out)
        return buffers

    def blend(self, layers: Sequence[np.ndarray]) -> np.ndarray:
        """Weighted sum of warped layers."""
        return self._sum(layers)

    def render(self, images: Sequence[np.ndarray]) -> np.ndarray:
        return self.blend(self.warp_all(images))
