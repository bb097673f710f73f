"""Rendering groups with absent cameras, and a formation wrapper that routes them (ROS-free).

A formation expects every camera's image; feeding black for an absent camera would average black
into the overlaps. `DegradedRenderer` instead feathers the present cameras' 30 m layers with the
confidence weights renormalized over the present cameras only (one cached `FixedFeather` per set of
present cameras), with the formation's current exposure gains and, with `vignetting: correct`, its
lens fall-off correction. Pixels seen only by absent cameras are black.

`RoutingFormation` is what the scheduler drives: complete groups go to the method's formation,
groups with a None image to the degraded renderer (no state jobs are made from them). It also
swaps the method's formation between groups (`swap`), discarding results of jobs of the previous
formation.
"""
from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from openpano_ros.core.formation.estimate.state import ExposureState, warp_levels
from openpano_ros.core.formation.estimate.temporal_policy import AcceptEvent
from openpano_ros.core.formation.protocol import Formation, Job, RenderRecord
from openpano_ros.core.formation.render.feather import FixedFeather
from openpano_ros.core.formation.render.gains import FalloffLevels, apply_gains
from openpano_ros.core.formation.runtime.stage_times import StageTimes
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, ProjectionBank
from openpano_ros.core.pipeline.group import Group, all_present
from openpano_ros.core.pipeline.job_process import PortableJob


class DegradedRenderer:
    def __init__(self, bank: ProjectionBank, radius: float = BASE_RADIUS_M) -> None:
        self.bank, self.radius = bank, radius
        self._feathers: dict[tuple[int, ...], FixedFeather] = {}  # at most 2^N - 1 entries
        self._falloffs: dict[tuple[int, ...], tuple[Sequence[np.ndarray], FalloffLevels | None]] = {}

    def _feather(self, present: tuple[int, ...]) -> FixedFeather:
        if present not in self._feathers:
            self._feathers[present] = FixedFeather(self.bank, self.radius, present)
        return self._feathers[present]

    def weights(self, present: Sequence[int]) -> list[np.ndarray]:
        """Float weights of the present cameras, summing to 1 wherever any of them sees."""
        return self._feather(tuple(present)).weights

    def _falloff(self, present: tuple[int, ...], source_levels: Sequence[np.ndarray]) -> FalloffLevels | None:
        """The fall-off correction on the present cameras' layers, warped once per accepted estimate."""
        kept = self._falloffs.get(present)
        if kept is None or kept[0] is not source_levels:  # a new accepted estimate is a new sequence
            levels = [source_levels[i] for i in present] if source_levels else []
            kept = self._falloffs[present] = source_levels, warp_levels(self._feather(present).layers, levels)
        return kept[1]

    def render(self, images: Sequence[np.ndarray | None], gains: np.ndarray | None = None,
               source_levels: Sequence[np.ndarray] = ()) -> np.ndarray:
        """The present cameras feathered, times `gains` (N cameras) and the fall-off correction of the
        accepted `source_levels` (ExposureState.source_levels; none: not corrected)."""
        present = tuple(i for i, image in enumerate(images) if image is not None)
        if not present:
            raise ValueError('no camera image to render')
        feather = self._feather(present)
        layers = feather.warp_all([image for image in images if image is not None])  # those of `present`
        if gains is not None:
            apply_gains(layers, np.asarray(gains, np.float64)[list(present)], self._falloff(present, source_levels))
        return feather.blend(layers)


class _Tagged:
    """A job result with the generation of the formation that made the job."""

    def __init__(self, generation: int, result: Any) -> None:
        self.generation, self.result = generation, result


@dataclass(frozen=True)
class _TaggedJob(PortableJob):
    """A formation's job whose result carries that formation's generation (portable if `job` is)."""

    generation: int
    job: Callable[[], Any]

    def __call__(self) -> _Tagged:
        return _Tagged(self.generation, self.job())

    @property
    def portable(self) -> bool:
        return isinstance(self.job, PortableJob) and self.job.portable


class RoutingFormation:
    """RoutedFormation (core.formation.protocol) over a swappable method formation; what the
    callers observe of the method (stage times, counters, radius switches, the last render) is read
    through it."""

    def __init__(self, formation: Formation, bank: ProjectionBank) -> None:
        self.formation = formation
        self.degraded = DegradedRenderer(bank)
        self.generation = 0
        self.degraded_renders = 0

    def swap(self, formation: Formation) -> None:
        """Use another formation from the next group on (call between groups, on the render thread)."""
        self.formation = formation
        self.generation += 1

    def render(self, images: Sequence[np.ndarray | None]) -> np.ndarray:
        if all_present(images):
            return self.formation.render(images)
        self.degraded_renders += 1
        return self.degraded.render(images, self.exposure.gains, self.exposure.source_levels)

    def jobs(self, group: Group, kinds: Collection[str]) -> dict[str, Job]:
        """The method's jobs, tagged with its generation; none from a group with an absent camera."""
        if not all_present(group.images):
            return {}
        return {kind: _TaggedJob(self.generation, job) for kind, job in self.formation.jobs(group, kinds).items()}

    def warm_up_jobs(self) -> dict[str, Job]:
        return self.formation.warm_up_jobs()

    def accept(self, result: Any, group_index: int) -> None:
        if isinstance(result, _Tagged):
            if result.generation != self.generation:
                return
            result = result.result
        self.formation.accept(result, group_index)

    def state(self) -> dict:
        return self.formation.state()

    def counters(self) -> dict[str, int]:
        return self.formation.counters()

    @property
    def stage_times(self) -> StageTimes:
        return self.formation.stage_times

    @property
    def events(self) -> Sequence[AcceptEvent]:
        return self.formation.events

    @property
    def exposure(self) -> ExposureState:
        return self.formation.exposure

    @property
    def last_render(self) -> RenderRecord | None:
        return self.formation.last_render
