"""Exposure gains applied to warped layers."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from openpano_ros.core.formation.render.seams import apply_gain

GAIN_TOLERANCE = 0.005  # gains closer to 1 than this are not applied


def unit_gain(gain: np.ndarray) -> bool:
    """A gain this close to 1 is not worth a pass over the pixels."""
    return bool(np.all(np.abs(np.asarray(gain) - 1.0) < GAIN_TOLERANCE))


def apply_gains(layers: Sequence[np.ndarray], gains: np.ndarray) -> None:
    """Multiply each uint8 layer in place by its per-channel gain (saturating; a table lookup)."""
    for layer, gain in zip(layers, gains):
        if unit_gain(gain):
            continue
        apply_gain(layer, float(np.mean(gain)) if layer.ndim == 2 else gain, dst=layer)
