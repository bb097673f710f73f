"""One assembly of the stitcher from its settings (core.pipeline.settings): rig -> ERP grid ->
projection bank -> formation (routed, so groups with an absent camera still render) -> scheduler,
plus the sector sampler. The node, replay, bench and evaluate all build their stitcher here.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from openpano_ros.core.formation.estimate.depth.numerics import depth_params
from openpano_ros.core.formation.methods import make_formation
from openpano_ros.core.formation.methods.routing import RoutingFormation
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.runtime.render_budget import budget_params
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import RADIUS_BANK_M, ProjectionBank
from openpano_ros.core.geometry.rig import Rig, load_camchain
from openpano_ros.core.geometry.sectors import SectorSampler
from openpano_ros.core.pipeline.scheduler import ScheduledStitcher
from openpano_ros.core.pipeline.settings import resolve
from openpano_ros.paths import default_calib


@dataclass
class Pipeline:
    """Everything one stitcher runs on; `close()` stops its worker and job process."""

    settings: dict
    calib: str
    rig: Rig
    grid: ErpGrid
    bank: ProjectionBank
    formation_params: FormationParams
    routing: RoutingFormation
    scheduler: ScheduledStitcher
    sectors: SectorSampler | None

    def make_formation(self, method: str) -> Any:
        """A fresh formation of `method` on this pipeline's bank (for a runtime method change)."""
        return make_formation(method, self.bank, self.formation_params)

    def warm_render(self) -> float:
        """Render blank images once on a formation of its own (this pipeline's state, seams and
        statistics untouched), so that the render's compiled kernels are loaded before the first
        group arrives; returns the seconds it took."""
        blank = [np.zeros((cam.height, cam.width, 3), np.uint8) for cam in self.rig.cameras]
        start = time.perf_counter()
        RoutingFormation(self.make_formation(self.settings['method']), self.bank).render(blank)
        return time.perf_counter() - start

    def close(self) -> None:
        self.scheduler.close()


def load_rig(settings: Mapping[str, Any]) -> tuple[str, Rig]:
    calib = settings['calib'] or default_calib()
    roll, pitch, yaw = (float(v) for v in settings['body_rpy_deg'])
    return calib, load_camchain(calib, settings['body_frame'], (roll, pitch, yaw))


def assemble(settings: Mapping[str, Any], *, rig: Rig | None = None, bank: ProjectionBank | None = None,
             formation_params: FormationParams | None = None, inline_first_estimate: bool = True,
             on_job_restart: Callable[[str], None] | None = None) -> Pipeline:
    """The stitcher of `settings` (checked by settings.resolve). `rig`/`bank` reuse ones already
    built for the same settings; `formation_params` overrides the frozen formation parameters
    (evaluation's ablations); its render_threads, render budget, depth entries and where layers are
    built (layer_builds) are the settings' values. A live node passes `inline_first_estimate=False`
    (see ScheduledStitcher) and its logger as `on_job_restart`."""
    settings = resolve(settings)
    calib, loaded = (settings['calib'] or default_calib(), rig) if rig is not None else load_rig(settings)
    grid = ErpGrid(settings['erp_width'], settings['erp_height'], np.radians(settings['vertical_span_deg']))
    if bank is None or bank.grid != grid:
        bank = ProjectionBank(loaded, grid, RADIUS_BANK_M, settings['bank_cache_dir'] or None)
    params = formation_params or FormationParams()
    params = replace(params, render_threads=settings['render_threads'], budget=budget_params(settings),
                     depth=depth_params(settings, params.depth),
                     background_builds=settings['layer_builds'] == 'background', vignetting=settings['vignetting'])
    routing = RoutingFormation(make_formation(settings['method'], bank, params), bank)
    scheduler = ScheduledStitcher(routing, settings['radius_every'], settings['exposure_every'],
                                  settings['queue_size'], settings['late_after_s'], settings['job_priority'],
                                  job_runner=settings['job_runner'],
                                  inline_first_estimate=inline_first_estimate, on_job_restart=on_job_restart,
                                  job_cpu_cores=settings['job_cpu_cores'])
    sectors = None
    if settings['sectors'] > 0:
        width, height = settings['sector_size']
        sectors = SectorSampler(grid, settings['sectors'], settings['sector_fov_deg'], (width, height))
    return Pipeline(settings, calib, loaded, grid, bank, params, routing, scheduler, sectors)
