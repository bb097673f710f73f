"""depth: `ours` with per-pixel depth in every overlap band instead of the gated mesh
(the estimate: core.formation.estimate.depth); accepts the depth and transport jobs' results and
pastes their composed band tables into the layers."""
from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from openpano_ros.core.formation.composition import AdaptiveSeams, Composition, PerOverlapRadius
from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import BandPatch
from openpano_ros.core.formation.estimate.depth.jobs import DepthJob, DepthWarmUp, TransportJob
from openpano_ros.core.formation.estimate.depth.numerics import OverlapDepth
from openpano_ros.core.formation.estimate.depth.results import DepthResult, TransportResult
from openpano_ros.core.formation.estimate.state import StateJob
from openpano_ros.core.formation.methods.seam import SeamFormation
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.protocol import Job
from openpano_ros.core.formation.render.overlap_bands import compose_layer
from openpano_ros.core.geometry.projection_bank import Layer, ProjectionBank
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.job_process import PortableJob

CARRY_MIN_DEG, CARRY_MIN_M = 0.05, 0.002  # smaller rig motions since an estimate leave its map where it is
FAR_DEPTH_M = 1000.0  # the depth estimate's far limit: a rig 1 m wide shows 0.2 px of parallax there at W = 1280


def depth_range(bank: ProjectionBank) -> tuple[float, float]:
    """Nearest and farthest depth (m) of the depth estimate: the bank's nearest radius and
    FAR_DEPTH_M. The bank's farthest radius (30 m by default) would clamp a farther background and
    misplace it by its parallax at 30 m (benchmarks.md, session 25)."""
    return min(bank.radii), max(max(bank.radii), FAR_DEPTH_M)


class DepthFormation(SeamFormation):
    """`ours` with per-pixel depth in every overlap band (the gated mesh is replaced by it).

    A depth job estimates the overlaps whose last estimate is at least `depth_every` groups old
    (all of them at first); between measurements it refines the accepted maps of a rig that moved
    little (`_refinable`)."""

    def __init__(self, bank: ProjectionBank, params: FormationParams = FormationParams()) -> None:
        super().__init__(bank, params, Composition(PerOverlapRadius(), AdaptiveSeams()))
        self.depth_params = depth_params = params.depth
        self.depth = DepthEstimator(bank.rig, bank.grid, bank.overlaps, depth_range(bank), depth_params)
        self.depths: dict[int, OverlapDepth] = {}  # accepted per overlap
        self._patches: dict[tuple[int, int], BandPatch] = {}
        self.depth_updates = {o.index: 0 for o in bank.overlaps}  # accepted depth updates per overlap
        self.fast_updates = {o.index: 0 for o in bank.overlaps}  # of which taken at once (scene change)
        self._estimated_at: dict[int, int] = {}  # overlap -> source group of its last depth job
        self._refinements: dict[int, int] = {}  # overlap -> its depth jobs since the last that measured
        self.depth_poses: dict[int, Pose] = {}  # overlap -> the rig's pose where its accepted map was estimated
        self._accepted_from: dict[int, int] = {}  # overlap -> source group of its accepted map
        self.transports = {o.index: 0 for o in bank.overlaps}  # accepted maps carried to a later pose
        self.off_calibration = {o.index: 0 for o in bank.overlaps}  # estimates whose matches left the epipolar
        # lines (the overlap went back to its radius band)
        self._transport_lag = 1  # groups from a transport job's source to its acceptance, last seen
        self._last_pose: tuple[int, Pose] | None = None  # (index, pose) of the last group asked for a transport

    def state(self) -> dict:
        return {**super().state(), 'depth_updates': dict(self.depth_updates), 'depth_transports': dict(self.transports),
                'depth_off_calibration': dict(self.off_calibration)}

    def warm_up_jobs(self) -> dict[str, PortableJob]:
        return {**super().warm_up_jobs(), 'depth': DepthWarmUp(self.depth)}

    def _job_makers(self) -> dict[str, Callable[[Group], Job | None]]:
        return {**super()._job_makers(), 'depth': self.depth_job, 'transport': self.transport_job}

    def radius_job(self, group: Group) -> StateJob | None:
        """Radius candidates until every overlap has an accepted depth map (afterwards the radius
        last accepted stays the fallback of unconfident pixels, and the depth jobs get the idle CPU)."""
        return None if len(self.depths) == len(self.bank.overlaps) else super().radius_job(group)

    def depth_job(self, group: Group) -> DepthJob | None:
        last = self._estimated_at
        overlaps = tuple(o.index for o in self.bank.overlaps
                         if o.index not in last or group.index - last[o.index] >= self.depth_params.depth_every)
        if not overlaps:
            return None
        self._estimated_at.update(dict.fromkeys(overlaps, group.index))
        refined = frozenset(p for p in overlaps if self._refinable(p, group.pose))
        self._refinements.update({p: self._refinements.get(p, 0) + 1 if p in refined else 0 for p in overlaps})
        return DepthJob(self.depth, group.index, group.complete_images(), overlaps, self.radii,
                        {p: d.inverse_depth for p, d in self.depths.items()}, group.pose, dict(self.depth_poses),
                        refined)

    def _refinable(self, overlap: int, pose: Pose | None) -> bool:
        """Whether the overlap's next estimate may refine its accepted map instead of measuring: fewer
        than `measure_every` - 1 refinements since it last measured, and the rig moved at most
        `refine_motion_m` since that map's pose (measured: at 3 m/s, 0.75 m between estimates, the
        refined maps lose accuracy; where the pose is unknown, so is the motion)."""
        p = self.depth_params
        if overlap not in self.depths or pose is None or overlap not in self.depth_poses:
            return False
        return (self._refinements.get(overlap, 0) + 1 < p.measure_every
                and pose.motion_from(self.depth_poses[overlap])[1] <= p.refine_motion_m)

    def transport_job(self, group: Group) -> TransportJob | None:
        """Where the rig moved since an accepted map's estimate: the maps carried to the pose
        predicted (constant velocity since the last group asked) for the group that will accept
        the result, `_transport_lag` groups on."""
        last, self._last_pose = self._last_pose, None if group.pose is None else (group.index, group.pose)
        if group.pose is None or last is None or not self.depth_poses:
            return None
        ahead = group.pose.extrapolated(last[1], self._transport_lag / max(1, group.index - last[0]))
        estimates = {p: (self.depths[p].inverse_depth, pose) for p, pose in self.depth_poses.items()}
        motions = [ahead.motion_from(pose) for pose in self.depth_poses.values()]
        if all(degrees < CARRY_MIN_DEG and metres < CARRY_MIN_M for degrees, metres in motions):
            return None
        return TransportJob(self.depth, group.index, group.complete_images(), group.pose, ahead, estimates,
                            {p: self._accepted_from[p] for p in estimates})

    def accept(self, result, group_index: int) -> None:
        if isinstance(result, TransportResult):
            self._accept_transport(result, group_index)
            return
        if not isinstance(result, DepthResult):
            super().accept(result, group_index)
            return
        with self.stage_times.stage('accept'):
            for p, depth in result.depths.items():
                if not depth.calibrated:  # back to the radius band, and to radius jobs
                    self.off_calibration[p] += 1
                    self._forget(p)
                    continue
                self.depths[p] = depth
                self.depth_updates[p] += 1
                self.fast_updates[p] += depth.fast
                self._accepted_from[p] = result.source_index
                if result.pose is None:
                    self.depth_poses.pop(p, None)
                else:
                    self.depth_poses[p] = result.pose
            self._patches.update(result.patches)
            self._recompose({c for o in self.bank.overlaps if o.index in result.depths for c in (o.left, o.right)})
        self.stage_times.job('depth', result.cpu_s)

    def _forget(self, overlap: int) -> None:
        """Drop an overlap's accepted depth and its bands (its layers compose its radius band again)."""
        self.depths.pop(overlap, None)
        self.depth_poses.pop(overlap, None)
        self._accepted_from.pop(overlap, None)
        for key in [key for key in self._patches if key[0] == overlap]:
            del self._patches[key]

    def _accept_transport(self, result: TransportResult, group_index: int) -> None:
        """The carried bands of the overlaps whose accepted map is still the one carried."""
        self._transport_lag = max(1, group_index - result.source_index)
        current = {p for p, source in result.based_on.items() if self._accepted_from.get(p) == source}
        patches = {key: patch for key, patch in result.patches.items() if key[0] in current}
        with self.stage_times.stage('accept'):
            for p in current:
                self.transports[p] += 1
            self._patches.update(patches)
            self._recompose({camera for _, camera in patches})
        self.stage_times.job('transport', result.cpu_s)

    def _snapshot(self) -> dict:
        return {**super()._snapshot(), 'patches': dict(self._patches)}

    def _compose(self, camera: int, state: dict) -> Layer:
        """Radius bands where no depth was accepted yet, the depth bands elsewhere (a radius band a
        depth band covers is not composed)."""
        patches = {p: patch for (p, c), patch in state['patches'].items() if c == camera}
        covered = patches if self.depth_params.half_width_px >= self.params.bands.half_width_px else {}
        radii = {p: radius for p, radius in state['radii'].items() if p not in covered}
        layer = compose_layer(self.bank, camera, radii, {}, self.params.bands)
        return paste_patches(layer, patches.values())


def paste_patches(layer: Layer, patches: Iterable[BandPatch]) -> Layer:
    """`layer` with composed bands written over its columns, in place (its arrays must be the
    caller's own); weights kept, floored where valid."""
    for patch in patches:
        cols = patch.columns
        if cols[-1] - cols[0] == len(cols) - 1:  # not wrapped: a slice writes faster
            cols = slice(int(cols[0]), int(cols[-1]) + 1)
        layer.map1[:, cols], layer.map2[:, cols], layer.valid[:, cols] = patch.map1, patch.map2, patch.valid
        layer.weight[:, cols] = np.where(patch.valid, np.maximum(layer.weight[:, cols], 1e-3), 0.0)
    return layer
