"""fixed_feather: 30 m layers, confidence feathering, shared exposure compensation."""
from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np

from openpano_ros.core.formation.estimate.state import (
    EstimatorWarmUp,
    ExposureResult,
    ExposureState,
    StateEstimator,
    record_job,
)
from openpano_ros.core.formation.estimate.temporal_policy import AcceptEvent
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.protocol import Job, RenderRecord, jobs_of
from openpano_ros.core.formation.render.feather import FixedFeather
from openpano_ros.core.formation.render.gains import apply_gains
from openpano_ros.core.formation.runtime.stage_times import StageTimes
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, ProjectionBank
from openpano_ros.core.pipeline.group import Group


class FeatherFormation:
    """fixed_feather: 30 m layers, confidence feathering, shared exposure compensation."""

    def __init__(self, bank: ProjectionBank, params: FormationParams = FormationParams()) -> None:
        self.bank = bank
        self.feather = FixedFeather(bank)
        self.layers = self.feather.layers
        self.exposure = ExposureState(StateEstimator(bank, params))
        self.last_render: RenderRecord | None = None
        self.events: list[AcceptEvent] = []  # a fixed radius never switches
        self.stage_times = StageTimes()

    def render(self, images: Sequence[np.ndarray]) -> np.ndarray:
        times = self.stage_times
        times.begin()
        with times.stage('warp'):
            layers = self.feather.warp_all(images)
        with times.stage('gains'):
            apply_gains(layers, self.exposure.gains, self.exposure.falloff_levels(self.layers))
        self.last_render = RenderRecord(layers, self.layers, {}, None)
        with times.stage('blend'):
            erp = self.feather.blend(layers)
        times.end()
        return erp

    def jobs(self, group: Group, kinds: Collection[str]) -> dict[str, Job]:
        return jobs_of({'exposure': self.exposure.job}, group, kinds)

    def warm_up_jobs(self) -> dict[str, EstimatorWarmUp]:
        return {'exposure': EstimatorWarmUp(self.exposure.estimator)}

    def accept(self, result, group_index: int) -> None:
        if isinstance(result, ExposureResult):
            with self.stage_times.stage('accept'):
                self.exposure.accept(result)
            record_job(self.stage_times, result)

    def state(self) -> dict:
        """Accepted state for diagnostics: radius per overlap (m), gains and fall-off at the edge of the
        field of view per camera."""
        return {'radii': {o.index: BASE_RADIUS_M for o in self.bank.overlaps}, 'gains': self.exposure.gains.tolist(),
                'vignetting_edge': self.exposure.vignetting_edge}

    def counters(self) -> dict[str, int]:
        return {}  # nothing to degrade
