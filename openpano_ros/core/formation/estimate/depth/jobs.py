"""The depth method's portable jobs: estimate, transport, warm-up."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import GreyViews
from openpano_ros.core.formation.estimate.depth.results import DepthResult, TransportResult
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.core.pipeline.job_process import PortableJob


@dataclass(frozen=True)
class DepthJob(PortableJob):
    """Band depth of some overlaps from one group, runnable in a job process."""

    depth: DepthEstimator
    source_index: int
    images: tuple[np.ndarray, ...]
    overlaps: tuple[int, ...]
    current: dict[int, float] = field(default_factory=dict)  # accepted radius per overlap (the fallback)
    accepted: dict[int, np.ndarray] = field(default_factory=dict)  # accepted inverse depth per overlap
    pose: Pose | None = None  # the rig's pose at the source group
    accepted_poses: dict[int, Pose] = field(default_factory=dict)  # where each accepted map was estimated
    refined: frozenset[int] = frozenset()  # overlaps refined from their accepted map instead of measured

    def __call__(self) -> DepthResult:
        self.depth.prepare()  # the geometry, built once (~2 s at 1280x640), is not the estimate's cost
        start = time.thread_time()
        views = GreyViews(self.images)
        depths, patches = self.depth.estimate(views, self.current, self.accepted_here(views), self.overlaps,
                                              self.refined)
        return DepthResult(self.source_index, depths, patches, time.thread_time() - start, self.pose)

    def accepted_here(self, views: GreyViews) -> dict[int, np.ndarray]:
        """The accepted maps of this job's overlaps carried to its group's pose, where both poses are
        known (the temporal blend compares maps of one pose)."""
        accepted = dict(self.accepted)
        for overlap in self.depth.overlaps:
            if self.pose is not None and overlap.index in self.overlaps and overlap.index in self.accepted_poses:
                accepted[overlap.index] = self.depth.carried(views, overlap, accepted[overlap.index],
                                                             self.accepted_poses[overlap.index], self.pose)
        return accepted


@dataclass(frozen=True)
class TransportJob(PortableJob):
    """The accepted depth maps carried from their estimates' poses to the pose a later group is
    predicted to have (`ahead`), chosen per pixel on the images of this group (`seen`), composed."""

    depth: DepthEstimator
    source_index: int
    images: tuple[np.ndarray, ...]
    seen: Pose
    ahead: Pose
    estimates: dict[int, tuple[np.ndarray, Pose]]  # overlap -> accepted inverse depth and its pose
    based_on: dict[int, int]  # overlap -> the estimate's source group

    def __call__(self) -> TransportResult:
        self.depth.prepare()
        start = time.thread_time()
        views, patches = GreyViews(self.images), {}
        for overlap in self.depth.overlaps:
            if overlap.index in self.estimates:
                carried = self.depth.without_tears(views, overlap, self.depth.carried(
                    views, overlap, *self.estimates[overlap.index], self.seen, self.ahead))
                for camera in (overlap.left, overlap.right):
                    patches[(overlap.index, camera)] = self.depth.patch(overlap, camera, carried)
        return TransportResult(self.source_index, self.based_on, patches, time.thread_time() - start)


@dataclass(frozen=True)
class DepthWarmUp(PortableJob):
    """Builds the depth estimator's geometry in the depth job process before its first estimate."""

    depth: DepthEstimator

    def __call__(self) -> None:
        self.depth.prepare()
