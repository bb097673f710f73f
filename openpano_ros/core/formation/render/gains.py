"""Exposure gains applied to warped layers, and the lenses' fall-off correction folded into them."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from openpano_ros.core.formation.render.seams import apply_gain, leveled_tables

GAIN_TOLERANCE = 0.005  # gains closer to 1 than this are not applied
FALLOFF_LEVELS = 256  # quantised fall-off corrections 1 .. MAX_CORRECTION, geometric steps (0.54 %)
MAX_CORRECTION = 4.0  # brightness at the edge of a view down to 1/4 is corrected


@dataclass(frozen=True, eq=False)
class FalloffLevels:
    """Per camera a uint8 level map over the ERP (`levels`, (H, W) each); level l multiplies the
    camera's gain by factors[l] (1 / V at that level)."""

    levels: tuple[np.ndarray, ...]
    factors: np.ndarray  # (FALLOFF_LEVELS,) float64


LEVEL_FACTORS = np.exp(np.arange(FALLOFF_LEVELS) * np.log(MAX_CORRECTION) / (FALLOFF_LEVELS - 1))


def correction_levels(log_falloff: np.ndarray) -> np.ndarray:
    """uint8 level of the correction 1 / V from log V (any shape; LEVEL_FACTORS[level] ~ 1 / V)."""
    step = np.log(MAX_CORRECTION) / (FALLOFF_LEVELS - 1)
    return np.clip(np.rint(-np.asarray(log_falloff) / step), 0, FALLOFF_LEVELS - 1).astype(np.uint8)


def unit_gain(gain: np.ndarray) -> bool:
    """A gain this close to 1 is not worth a pass over the pixels."""
    return bool(np.all(np.abs(np.asarray(gain) - 1.0) < GAIN_TOLERANCE))


@njit(cache=True, nogil=True)
def _leveled_lookup(layer, tables, levels):
    """layer[y, x, c] = tables[levels[y, x], c, layer[y, x, c]] in place."""
    height, width, channels = layer.shape
    for y in range(height):
        for x in range(width):
            table = tables[levels[y, x]]
            for c in range(channels):
                layer[y, x, c] = table[c, layer[y, x, c]]


def apply_gains(layers: Sequence[np.ndarray], gains: np.ndarray, falloff: FalloffLevels | None = None) -> None:
    """Multiply each uint8 layer in place by its per-channel gain (saturating; a table lookup), with
    `falloff` by the gain at each pixel's fall-off level."""
    for i, (layer, gain) in enumerate(zip(layers, gains)):
        if falloff is None:
            if not unit_gain(gain):
                apply_gain(layer, float(np.mean(gain)) if layer.ndim == 2 else gain, dst=layer)
            continue
        channels = 1 if layer.ndim == 2 else layer.shape[2]
        tables = leveled_tables(np.mean(gain) if layer.ndim == 2 else gain, falloff.factors, channels)
        _leveled_lookup(layer.reshape(*layer.shape[:2], -1), tables, falloff.levels[i])
