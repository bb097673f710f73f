"""Frozen parameters shared by the formation methods (what tells the seam presets apart: core.formation.composition)."""
from __future__ import annotations

from dataclasses import dataclass, field

from openpano_ros.core.formation.estimate.depth.numerics import DepthParams
from openpano_ros.core.formation.estimate.exposure import ExposureParams
from openpano_ros.core.formation.estimate.local_mesh import MeshParams
from openpano_ros.core.formation.estimate.radius import RadiusParams
from openpano_ros.core.formation.render.fusion import FusionParams
from openpano_ros.core.formation.render.overlap_bands import BandParams
from openpano_ros.core.formation.render.seams import SeamParams
from openpano_ros.core.formation.runtime.render_budget import BudgetParams


@dataclass(frozen=True)
class FormationParams:
    """Shared settings of every method (paper's frozen values as defaults; pixel lengths are given
    at 1280 ERP columns and scaled to the bank's ERP width by the formations)."""

    static_gains: tuple[tuple[float, float, float], ...] | None = None  # per-camera colour calibration
    temporal_policy: str = 'ours'  # immediate | two_confirmation | ours
    exposure: ExposureParams = field(default_factory=ExposureParams)
    bands: BandParams = field(default_factory=BandParams)
    seams: SeamParams = field(default_factory=SeamParams)
    fusion: FusionParams = field(default_factory=FusionParams)
    radius: RadiusParams = field(default_factory=RadiusParams)
    mesh: MeshParams = field(default_factory=MeshParams)
    render_threads: int = 2  # threads one render may use (core.formation.runtime.render_threads; same output)
    budget: BudgetParams = field(default_factory=BudgetParams)  # degradation over the deadline (render_budget)
    depth: DepthParams = field(default_factory=DepthParams)  # method `depth` (core.formation.estimate.depth.numerics)
    background_builds: bool = False  # accepted layers built off the render thread (core.formation.runtime.layer_builds)
    vignetting: str = 'off'  # 'off': the lenses' fall-off is estimated and reported; 'correct': also divided out

    def __post_init__(self) -> None:
        if self.render_threads < 1:
            raise ValueError(f'render_threads must be >= 1, got {self.render_threads}')

