"""The Formation interface the scheduler drives (core.pipeline.scheduler), its job kinds, and the
record of a render that evaluation reads.

A formation renders a group with its accepted state, makes the state jobs due on a group (each
reads only that group and returns a result tagged with the group's index), and accepts finished
results on the render side. The methods (core.formation.methods) implement it; the router for
absent cameras (methods.routing) implements it over them.
"""
from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from openpano_ros.core.formation.estimate.state import ExposureState
from openpano_ros.core.formation.estimate.temporal_policy import AcceptEvent
from openpano_ros.core.formation.runtime.stage_times import StageTimes
from openpano_ros.core.geometry.projection_bank import Layer
from openpano_ros.core.pipeline.group import Group

JOB_KINDS = ('exposure', 'radius', 'depth', 'transport')
Job = Callable[[], Any]  # a state job; a core.pipeline.job_process.PortableJob may run in a job process


@dataclass(frozen=True)
class RenderRecord:
    """What the last render used, for evaluation (references, no copies): each camera's warped
    layer, the layers (remaps and masks), the seam path per overlap (empty without seams) and the
    gains still to apply to the warped layers (None where they carry them already)."""

    warped: Sequence[np.ndarray]
    layers: Sequence[Layer]
    seams: dict
    gains: np.ndarray | None


class Formation(Protocol):
    """One formation method's state, jobs and render."""

    @property
    def stage_times(self) -> StageTimes:
        """Per-stage render times and accepted jobs' CPU times."""
        ...

    @property
    def last_render(self) -> RenderRecord | None:
        """What the last render did (None before the first)."""
        ...

    @property
    def events(self) -> Sequence[AcceptEvent]:
        """The accepted radius switches (empty where the radius never switches)."""
        ...

    @property
    def exposure(self) -> ExposureState:
        """The accepted exposure gains and lens fall-off (also what renders a group with an absent camera)."""
        ...

    def render(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """The ERP of one group with the accepted state."""
        ...

    def jobs(self, group: Group, kinds: Collection[str]) -> dict[str, Job]:
        """The jobs of `kinds` (of JOB_KINDS, in that order of asking) this formation has due on
        `group`, by kind. Making a job may advance the formation's own schedule (a depth job marks
        its overlaps as estimated), so the scheduler asks only for kinds it will submit."""
        ...

    def warm_up_jobs(self) -> dict[str, Job]:
        """Per job kind, a job that readies the process its jobs run in (estimator built, kernels
        compiled); empty when none needs it."""
        ...

    def accept(self, result: Any, group_index: int) -> None:
        """Offer a finished job's result (which carries its source-group index) at group `group_index`."""
        ...

    def state(self) -> dict:
        """The accepted state for diagnostics: 'radii' per overlap (m), 'gains' per camera."""
        ...

    def counters(self) -> dict[str, int]:
        """Counters of what the renders did (the render budget's degradations; empty where none)."""
        ...


class RoutedFormation(Formation, Protocol):
    """What the scheduler drives: a formation that also renders groups with absent cameras (None
    entries) and makes no jobs from them (core.formation.methods.routing)."""

    def render(self, images: Sequence[np.ndarray | None]) -> np.ndarray:
        """The ERP of one group with the accepted state."""
        ...


def jobs_of(makers: dict[str, Callable[[Group], Job | None]], group: Group, kinds: Collection[str]) -> dict[str, Job]:
    """`Formation.jobs` from a table kind -> job maker (a maker returns None when nothing is due)."""
    made = {kind: makers[kind](group) for kind in kinds if kind in makers}
    return {kind: job for kind, job in made.items() if job is not None}
