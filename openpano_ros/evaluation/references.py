"""Reference formations of `openpano evaluate` on synthetic scenes (rows next to the methods).

- `TrueDepthFormation`: every layer's bands projected at each group's own true depth, what the true
  geometry reaches (the `true_depth` row);
- `CadenceTrueDepthFormation`: `depth` with each estimate replaced by its source group's true depth,
  what a perfect estimator reaches at the pipeline's cadence, where an overlap's estimate is taken
  every `depth_every` groups and accepted on a later group while the rig moves on (`true_depth_cadence`).

Both take the group's true depth through `set_true_depth` before the group is processed.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import GreyViews
from openpano_ros.core.formation.estimate.depth.jobs import DepthJob
from openpano_ros.core.formation.estimate.depth.numerics import MEASURED, OverlapDepth
from openpano_ros.core.formation.estimate.depth.results import DepthResult
from openpano_ros.core.formation.methods.depth import DepthFormation
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.pipeline.group import Group


def true_inverse_depth(depth: np.ndarray, depth_range: tuple[float, float]) -> np.ndarray:
    """float32 inverse of a true ERP depth (inf: sky), clamped to `depth_range` (the estimate's:
    methods.depth.depth_range)."""
    low, high = depth_range
    return (1.0 / np.clip(np.nan_to_num(depth, nan=high, posinf=high), low, high)).astype(np.float32)


def true_measurements(estimator: DepthEstimator, inverse_depth: np.ndarray) -> dict[int, OverlapDepth]:
    """A true ERP inverse depth (H, W of the output grid) as every overlap's flow-grid measurement."""
    fg, grid = estimator.flow_grid, estimator.grid
    if inverse_depth.shape != fg.shape:  # the output pixel nearest each flow-grid ray (rows span pole to pole)
        rows = np.rint(np.arange(fg.height) * (grid.height - 1) / (fg.height - 1)).astype(np.intp)
        columns = np.rint(np.arange(fg.width) * grid.width / fg.width).astype(np.intp) % grid.width
        inverse_depth = inverse_depth[np.ix_(rows, columns)]
    measured = {}
    for overlap in estimator.overlaps:
        band = np.ascontiguousarray(inverse_depth[:, estimator.output_band(overlap).coarse_columns], np.float32)
        measured[overlap.index] = OverlapDepth(band, np.ones_like(band), np.full(band.shape, MEASURED, np.uint8))
    return measured


class TrueDepthFormation(DepthFormation):
    """Every layer's bands projected at the scene's true depth of each group."""

    def __init__(self, bank: ProjectionBank, params: FormationParams = FormationParams()) -> None:
        super().__init__(bank, replace(params, background_builds=False))  # each group's own true depth

    def set_true_depth(self, depth: np.ndarray) -> None:
        """The true ERP depth (H, W) of the next group (inf: sky, clamped to the depth estimate's range)."""
        inverse = true_inverse_depth(depth, self.depth.depth_range)
        for overlap in self.bank.overlaps:
            band = inverse[:, self.depth.output_band(overlap).columns]
            for camera in (overlap.left, overlap.right):
                self._patches[(overlap.index, camera)] = self.depth.patch(overlap, camera, band)
        self._recompose(set(range(self.n)))

    def depth_job(self, group: Group):
        return None


@dataclass(frozen=True)
class TrueDepthJob(DepthJob):
    """A depth job whose measurement is its group's true ERP inverse depth."""

    truth: np.ndarray | None = None

    def __call__(self) -> DepthResult:
        if self.truth is None:  # set_true_depth gives every job its group's truth
            raise ValueError('a true-depth job without the true depth')
        measured, views = true_measurements(self.depth, self.truth), GreyViews(self.images)
        depths, patches = self.depth.settled({p: measured[p] for p in self.overlaps}, self.accepted_here(views), views)
        return DepthResult(self.source_index, depths, patches, pose=self.pose)


class CadenceTrueDepthFormation(DepthFormation):
    """`depth` whose estimates are the true depth of their source groups."""

    def __init__(self, bank: ProjectionBank, params: FormationParams = FormationParams()) -> None:
        super().__init__(bank, params)
        self._truth: np.ndarray | None = None

    def set_true_depth(self, depth: np.ndarray) -> None:
        """The true ERP depth (H, W) of the next group."""
        self._truth = true_inverse_depth(depth, self.depth.depth_range)

    def depth_job(self, group: Group):
        job = super().depth_job(group)
        return None if job is None else TrueDepthJob(**vars(job), truth=self._truth)
