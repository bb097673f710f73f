"""ERP formation state and per-group rendering for the method presets (see core.methods).

A formation renders every group from its own images with the latest accepted state and
creates the background jobs the scheduler runs: jobs read only their group's images and the
read-only projection bank, and return results tagged with their source-group index; the
formation accepts them on the render side.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from openpano_ros.core.exposure import ExposureCompensator, ExposureParams
from openpano_ros.core.feather import FixedFeather
from openpano_ros.core.projection_bank import ProjectionBank
from openpano_ros.core.scheduler import Group

GAIN_TOLERANCE = 0.005  # gains closer to 1 than this are not applied


@dataclass(frozen=True)
class FormationParams:
    """Shared settings of every method (paper's frozen values as defaults)."""

    static_gains: tuple[tuple[float, float, float], ...] | None = None  # per-camera colour calibration
    exposure: ExposureParams = field(default_factory=ExposureParams)


@dataclass(frozen=True)
class ExposureResult:
    source_index: int
    log_gains: np.ndarray | None


def apply_gains(layers: Sequence[np.ndarray], gains: np.ndarray) -> None:
    """Multiply each uint8 layer in place by its per-channel gain (saturating)."""
    for layer, gain in zip(layers, gains):
        if np.all(np.abs(gain - 1.0) < GAIN_TOLERANCE):
            continue
        scale = float(gain.mean()) if layer.ndim == 2 else tuple(float(g) for g in gain) + (0.0,) * (4 - len(gain))
        cv2.multiply(layer, scale, dst=layer)


class ExposureState:
    """Exposure compensation shared by all methods: estimation job and accepted gains."""

    def __init__(self, bank: ProjectionBank, params: FormationParams) -> None:
        self.bank = bank
        self.compensator = ExposureCompensator(len(bank.rig), 3, params.static_gains, params.exposure)

    def job(self, group: Group):
        bank, compensator, index, images = self.bank, self.compensator, group.index, list(group.images)

        def estimate() -> ExposureResult:
            layers = [bank.base(i).warp(image) for i, image in enumerate(images)]
            valid = [bank.base(i).valid for i in range(len(images))]
            return ExposureResult(index, compensator.estimate(layers, valid, bank.overlaps))
        return estimate

    def accept(self, result: ExposureResult) -> None:
        self.compensator.update(result.log_gains)

    @property
    def gains(self) -> np.ndarray:
        return self.compensator.gains


class FeatherFormation:
    """fixed_feather: 30 m layers, confidence feathering, shared exposure compensation."""

    def __init__(self, bank: ProjectionBank, params: FormationParams = FormationParams()) -> None:
        self.bank = bank
        self.feather = FixedFeather(bank)
        self.exposure = ExposureState(bank, params)

    def render(self, images: Sequence[np.ndarray]) -> np.ndarray:
        layers = self.feather.warp_all(images)
        apply_gains(layers, self.exposure.gains)
        return self.feather.blend(layers)

    def radius_job(self, group: Group):
        return None

    def exposure_job(self, group: Group):
        return self.exposure.job(group)

    def accept(self, result, group_index: int) -> None:
        if isinstance(result, ExposureResult):
            self.exposure.accept(result)

    def state(self) -> dict:
        """Accepted state for diagnostics: radius per overlap (m) and gains per camera."""
        return {'radii': {o.index: 30.0 for o in self.bank.overlaps}, 'gains': self.exposure.gains.tolist()}
