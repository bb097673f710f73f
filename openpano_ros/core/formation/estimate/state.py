"""Radius and exposure estimation from one group (the seam presets' state jobs) and the
accepted exposure state every method shares.

An estimator pickles as its recipe (rig, grid, radii, parameters): a job process rebuilds an
equal one once and keeps it (core.formation.estimate.process_cache).
"""
from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import partial

import cv2
import numpy as np

from openpano_ros.core.formation.composition import Composition
from openpano_ros.core.formation.estimate.exposure import ExposureCompensator
from openpano_ros.core.formation.estimate.local_mesh import MeshResult
from openpano_ros.core.formation.estimate.process_cache import kept
from openpano_ros.core.formation.estimate.radius import RadiusCandidate, RadiusSelector
from openpano_ros.core.formation.estimate.vignetting import (
    FalloffState,
    VignettingEstimator,
    VignettingFit,
    delivered,
    falloff,
    pixel_angles,
)
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.render.gains import LEVEL_FACTORS, FalloffLevels, correction_levels
from openpano_ros.core.formation.render.seams import seam_cost
from openpano_ros.core.formation.runtime.stage_times import StageTimes
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import Layer, ProjectionBank
from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.job_process import PortableJob

T_STEP = 1.1 / 255  # t (angle / half field of view) of the fall-off correction's lookup, 0 .. 1.1


@dataclass(frozen=True)
class ExposureResult:
    source_index: int
    log_gains: np.ndarray | None
    cpu_s: float = float('nan')  # CPU seconds of the job (its thread)
    vignetting: VignettingFit | None = None  # fall-off and log gains fitted jointly; None: not observable


@dataclass(frozen=True)
class RadiusResult:
    """A radius job's output: candidates per overlap (and meshes at the proposed radii)."""

    source_index: int
    candidates: dict[int, RadiusCandidate]
    meshes: dict[int, tuple[float, MeshResult]]
    cpu_s: float = float('nan')  # CPU seconds of the job (its thread)


class StateEstimator:
    """A formation's background estimations from one group's images and the read-only bank:
    radius candidates (with meshes), exposure log gains and the lenses' fall-off; a formation without a
    `composition` (the feather) has exposure only. It pickles as its recipe (rig, grid, radii, parameters,
    composition), so a job process rebuilds (and keeps) an equal one."""

    def __init__(self, bank: ProjectionBank, params: FormationParams, composition: Composition | None = None) -> None:
        self.bank, self.params, self.composition = bank, params, composition
        self.compensator = ExposureCompensator(bank, params.static_gains, params.exposure)
        self.vignetting = VignettingEstimator(bank, self.compensator.static)
        self.selector = None
        if composition is not None and composition.radius.estimates:
            self.selector = RadiusSelector(bank.rig, bank, params.radius,
                                           cost_fn=partial(seam_cost, params=params.seams.scaled_to(bank.grid.width)))
            self.selector.prepare()

    def __reduce__(self):
        bank = self.bank
        return rebuilt_estimator, (bank.rig, bank.grid, tuple(bank.radii), bank.cache_dir, self.params,
                                   self.composition)

    def radius(self, images: Sequence[np.ndarray], current: dict[int, float], index: int) -> RadiusResult:
        if self.selector is None or self.composition is None:
            raise RuntimeError('this estimator chooses no radius')
        candidates = self.selector.estimate(list(images), current, source_group=index)
        meshes = self.composition.mesh.fit(candidates, self.bank.overlaps, self.bank.grid, self.params.bands,
                                           self.params.mesh)
        return RadiusResult(index, candidates, meshes)

    def exposure(self, images: Sequence[np.ndarray], index: int) -> ExposureResult:
        return ExposureResult(index, self.compensator.estimate(list(images)),
                              vignetting=self.vignetting.estimate(images))


_ESTIMATORS: OrderedDict = OrderedDict()  # what a job process rebuilt, most recent last


def rebuilt_estimator(rig: Rig, grid: ErpGrid, radii: tuple[float, ...], cache_dir, params: FormationParams,
                      composition: Composition | None) -> StateEstimator:
    """The estimator of this recipe, built once per process (methods on one bank share it)."""
    def make() -> StateEstimator:
        bank = next((e.bank for e in _ESTIMATORS.values()
                     if (e.bank.rig.fingerprint, e.bank.grid, tuple(e.bank.radii)) == (rig.fingerprint, grid, radii)),
                    None)
        return StateEstimator(bank or ProjectionBank(rig, grid, radii, cache_dir), params, composition)
    return kept(_ESTIMATORS, (rig.fingerprint, grid, radii, params, composition), make)


@dataclass(frozen=True)
class StateJob(PortableJob):
    """One background estimation from one group, runnable in a job process."""

    estimator: StateEstimator
    kind: str  # 'radius' | 'exposure'
    source_index: int
    images: tuple[np.ndarray, ...]
    current: dict[int, float] = field(default_factory=dict)  # accepted radius per overlap (radius jobs)

    def __call__(self) -> RadiusResult | ExposureResult:
        start = time.thread_time()
        if self.kind == 'radius':
            result = self.estimator.radius(self.images, self.current, self.source_index)
        else:
            result = self.estimator.exposure(self.images, self.source_index)
        return replace(result, cpu_s=time.thread_time() - start)


def record_job(times: StageTimes, result) -> None:
    """The CPU time of an accepted radius or exposure update."""
    if isinstance(result, (RadiusResult, ExposureResult)):
        times.job('radius' if isinstance(result, RadiusResult) else 'exposure', result.cpu_s)


@dataclass(frozen=True)
class EstimatorWarmUp(PortableJob):
    """Makes a job process rebuild an estimator (its bank) before the first real job needs it."""

    estimator: StateEstimator

    def __call__(self) -> None:
        return None


def warp_levels(layers: Sequence[Layer], source_levels: Sequence[np.ndarray]) -> FalloffLevels | None:
    """The fall-off correction on these layers' ERP pixels: each camera's level image warped by its
    layer's tables (None without levels: off or not yet estimated)."""
    if not source_levels:
        return None
    return FalloffLevels(tuple(layer.warp(source, cv2.INTER_NEAREST) for layer, source in zip(layers, source_levels)),
                         LEVEL_FACTORS)


class ExposureState:
    """Accepted exposure gains and lens fall-off shared by all methods (measured by the formation's
    StateEstimator). With `vignetting` 'off' the render applies the seam-band gains
    (estimate.exposure) and the fall-off is only reported; with 'correct' it applies the fall-off's
    correction (`falloff_levels`) and the gains fitted jointly with it (the seam-band gains absorb part
    of the fall-off where the seam is not at equal angles from both axes); a camera's flat field, where
    the camchain has one, replaces its estimated fall-off."""

    def __init__(self, estimator: StateEstimator) -> None:
        self.estimator = estimator
        self.compensator = estimator.compensator
        self.falloff = FalloffState(self.compensator.params.smoothing)
        self._t_index: list[np.ndarray] = []  # per camera t of its image pixels in 256 steps of T_STEP, uint8
        self._flat_levels: list[np.ndarray | None] = []  # per camera its flat field's levels (None: estimated)
        self._source_levels: list[np.ndarray] = []  # per camera the correction level of its pixels
        self._warped: tuple[list[np.ndarray], FalloffLevels | None] | None = None  # the layers last asked about
        if estimator.params.vignetting == 'correct':
            for camera in estimator.bank.rig.cameras:  # the layers' tables read the delivered image
                t = delivered(camera, pixel_angles(camera)[0])
                self._t_index.append(np.clip(np.rint(t / T_STEP), 0, 255).astype(np.uint8))
                flat = camera.flat_field
                self._flat_levels.append(None if flat is None else delivered(
                    camera, correction_levels(np.log(np.maximum(flat.falloff, 1e-6)))))

    def job(self, group: Group) -> StateJob:
        return StateJob(self.estimator, 'exposure', group.index, group.complete_images())

    def accept(self, result: ExposureResult) -> None:
        self.compensator.update(result.log_gains)
        self.falloff.update(result.vignetting)
        coefficients = self.falloff.coefficients
        if self._t_index and coefficients is not None and result.vignetting is not None:
            t = np.arange(256) * T_STEP  # a table per camera from t to the level, then one lookup per pixel
            self._source_levels = [cv2.LUT(index, correction_levels(np.log(falloff(c, t)))) if flat is None else flat
                                   for index, c, flat in zip(self._t_index, coefficients, self._flat_levels)]
            self._warped = None

    @property
    def source_levels(self) -> list[np.ndarray]:
        """Per camera the accepted correction level of its image pixels ([] while it is off or not yet
        estimated); a new list on every change, never changed in place."""
        return self._source_levels

    def falloff_levels(self, layers: Sequence[Layer]) -> FalloffLevels | None:
        """`warp_levels` of the accepted levels on these layers, kept while both stay (the feather's
        fixed layers: once per estimate)."""
        if self._warped is None or any(a is not layer.map1 for a, layer in zip(self._warped[0], layers)):
            self._warped = [layer.map1 for layer in layers], warp_levels(layers, self._source_levels)
        return self._warped[1]

    @property
    def gains(self) -> np.ndarray:
        if self._source_levels and self.falloff.log_gains is not None:
            return self.compensator.static * np.exp(-self.falloff.log_gains)
        return self.compensator.gains

    @property
    def vignetting_edge(self) -> list[float]:
        """Accepted brightness at the edge of each camera's field of view ([] before an estimate)."""
        return self.falloff.edge
