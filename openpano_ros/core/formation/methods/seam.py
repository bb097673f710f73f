"""The seam presets (fixed_radius, global_radius, per_seam, ours): seam-controlled two-band fusion
over overlap-band layers composed from the accepted radii (and meshes).

A formation renders every group from its own images with the latest accepted state and creates
the background jobs the scheduler runs; jobs read only their group's images and the read-only
projection bank and return results tagged with their source-group index, accepted here on the
render side.

Longer than most modules (~280 lines of one class): the render's stages, the acceptance and the
layer builds of the accepted state share the class's buffers.
"""
from __future__ import annotations

import copy
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from openpano_ros.core.formation.composition import Composition
from openpano_ros.core.formation.estimate.local_mesh import keep_mesh
from openpano_ros.core.formation.estimate.state import (
    EstimatorWarmUp,
    ExposureResult,
    ExposureState,
    StateEstimator,
    StateJob,
    record_job,
    warp_levels,
)
from openpano_ros.core.formation.estimate.temporal_policy import AcceptEvent, RadiusStates
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.protocol import Job, RenderRecord, jobs_of
from openpano_ros.core.formation.render.fusion import FusionMasks, TwoBandFusion, fusion_masks
from openpano_ros.core.formation.render.gains import FalloffLevels, unit_gain
from openpano_ros.core.formation.render.overlap_bands import compose_layer
from openpano_ros.core.formation.render.partial_warp import PartialWarp, margin_needed, needed_masks
from openpano_ros.core.formation.render.seams import SeamTracker
from openpano_ros.core.formation.runtime.layer_builds import LayerBuilds
from openpano_ros.core.formation.runtime.render_budget import REUSE_SEAMS, SKIP_MARGIN_STRIPS, RenderBudget
from openpano_ros.core.formation.runtime.render_threads import parallel_map
from openpano_ros.core.formation.runtime.stage_times import StageTimes
from openpano_ros.core.geometry.projection_bank import Layer, ProjectionBank
from openpano_ros.core.pipeline.group import Group

SEAM_SEARCH_WIDTH = 1280  # seams of ERPs at least twice as wide are searched on a grid this wide or wider


def seam_search_step(width: int, height: int) -> int:
    """Every how many rows and columns of a width x height ERP its seams are searched: width //
    SEAM_SEARCH_WIDTH where that divides both (the seam's cost and path scale with the pixels), else 1."""
    step = width // SEAM_SEARCH_WIDTH
    return step if step > 1 and width % step == 0 and height % step == 0 else 1


@dataclass(frozen=True)
class LayerSet:
    """Layers of one accepted state, their partial warps (cores; margin strips by (overlap, camera)),
    the fusion's data of their validity masks and the accepted fall-off correction on them
    (`vignetting: correct`; warped from the exposure's source levels `levels`)."""

    layers: list[Layer]
    warps: list[PartialWarp]
    margin_warps: dict[tuple[int, int], PartialWarp]
    masks: FusionMasks
    levels: list[np.ndarray]
    falloff: FalloffLevels | None


class SeamFormation:
    """Seam-controlled two-band fusion over overlap-band layers (fixed_radius ... ours), of the stages
    `composition` names (core.formation.composition)."""

    def __init__(self, bank: ProjectionBank, params: FormationParams, composition: Composition) -> None:
        self.bank, self.params, self.composition = bank, params, composition
        self.n = len(bank.rig)
        self.estimator = StateEstimator(bank, params, composition)
        self.exposure = ExposureState(self.estimator)
        width = bank.grid.width
        self.fusion = TwoBandFusion(bank.grid, self.n, params.fusion.scaled_to(width), threads=params.render_threads)
        self.seam_step = seam_search_step(bank.grid.width, bank.grid.height)
        seams = params.seams.scaled_to(width // self.seam_step)
        self.trackers = {o.index: SeamTracker.for_overlap(o, width, seams, self.seam_step) for o in bank.overlaps}
        self.states = RadiusStates(params.temporal_policy, composition.radius.keys(bank.overlaps))
        self.selector = self.estimator.selector
        self.flows: dict[int, np.ndarray] = {}  # accepted mesh flows per overlap
        self._mesh_trials: dict[int, np.ndarray] = {}
        self.layers: list[Layer] = [bank.base(i) for i in range(self.n)]
        band = max(t.band_half_width(composition.seams.adaptive) for t in self.trackers.values())
        # a path of the search grid reaches one search column further from the rounded centre
        self._band = band if self.seam_step == 1 else self.seam_step * (band + 1)
        self._dirty: set[int] = set()  # cameras whose accepted state changed since their layer was built
        self.builds: LayerBuilds[LayerSet] | None = LayerBuilds() if params.background_builds else None
        self._install(self._build(set(), {}, self.layers, self.exposure.source_levels))
        self._buffers: dict[tuple[int, ...], list[np.ndarray]] = {}
        self.last_render: RenderRecord | None = None  # warped buffers are reused, written where read
        self.stage_times = StageTimes()
        self.budget = RenderBudget(params.budget)
        self._renders = 0
        self._strip_warped: dict[tuple[int, int], int] = {}  # margin strip -> render that last warped it

    # -- state ------------------------------------------------------------------------------------
    @property
    def radii(self) -> dict[int, float]:
        """Accepted radius per overlap."""
        return self.composition.radius.per_overlap(self.states.radii, self.bank.overlaps)

    @property
    def events(self) -> list[AcceptEvent]:
        """Every accepted radius switch (for the temporal-policy ablation)."""
        return self.states.events

    def state(self) -> dict:
        return {'radii': self.radii, 'gains': self.exposure.gains.tolist(), 'meshes': sorted(self.flows),
                'vignetting_edge': self.exposure.vignetting_edge}

    def counters(self) -> dict[str, int]:
        return self.budget.counters()

    # -- layers of the accepted state (inline, or off the render thread: core.formation.runtime.layer_builds)
    def _snapshot(self) -> dict:
        """What the layers are composed from, copied on the render thread: radii and kept meshes."""
        return {'radii': dict(self.radii), 'flows': dict(self.flows)}

    def _compose(self, camera: int, state: dict) -> Layer:
        return compose_layer(self.bank, camera, state['radii'], state['flows'], self.params.bands)

    def _build(self, cameras: set[int], state: dict, base: Sequence[Layer], levels: list[np.ndarray]) -> LayerSet:
        """`base` with the layers of `cameras` composed from `state`, the partial warps of them all
        (cores and margin strips, core.formation.render.partial_warp) and the fall-off `levels` on them."""
        layers = [self._compose(c, state) if c in cameras else layer for c, layer in enumerate(base)]
        cores, strips = needed_masks(self.bank.overlaps, [layer.valid for layer in layers], self._band,
                                     self.fusion.read_margin)
        return LayerSet(layers, [PartialWarp(layer, mask) for layer, mask in zip(layers, cores)],
                        {key: PartialWarp(layers[key[1]], mask) for key, mask in strips.items()},
                        fusion_masks([layer.valid for layer in layers]), levels, warp_levels(layers, levels))

    @staticmethod
    def _relevel(built: LayerSet, levels: list[np.ndarray]) -> LayerSet:
        """`built` with a new fall-off estimate's `levels` warped on its layers."""
        return replace(built, levels=levels, falloff=warp_levels(built.layers, levels))

    def _install(self, built: LayerSet) -> None:
        if built.layers is not self.layers:  # (a new fall-off correction keeps the warped margin strips)
            self._strip_warped = {}
        self._built, self.layers, self._warps, self._margin_warps = built, built.layers, built.warps, built.margin_warps
        self._masks = built.masks

    def _recompose(self, cameras: set[int]) -> None:
        """Rebuild the layers of `cameras` from the accepted state, or only the fall-off correction on
        them when a new one was accepted: at once, or on the build thread (installed by a later render's
        `_install_finished_build`; meanwhile the render applies the previous correction)."""
        self._dirty |= cameras
        levels = self.exposure.source_levels
        if (not self._dirty and self._built.levels is levels) or (self.builds is not None and self.builds.busy):
            return
        cameras, self._dirty = self._dirty, set()
        build = (partial(self._build, cameras, self._snapshot(), tuple(self.layers), levels) if cameras
                 else partial(self._relevel, self._built, levels))
        if self.builds is None:
            self._install(build())
        else:
            self.builds.start(build)

    def _install_finished_build(self) -> None:
        """Render start: install a finished background build, then build what was accepted meanwhile."""
        built = self.builds.take() if self.builds is not None else None
        if built is not None and self.builds is not None:
            self._install(built)
            self.stage_times.job('build', self.builds.last_cpu_s)
            self._recompose(set())

    # -- jobs (worker thread) ---------------------------------------------------------------------
    def jobs(self, group: Group, kinds: Collection[str]) -> dict[str, Job]:
        return jobs_of(self._job_makers(), group, kinds)

    def _job_makers(self) -> dict[str, Callable[[Group], Job | None]]:
        return {'exposure': self.exposure.job, 'radius': self.radius_job}

    def radius_job(self, group: Group) -> StateJob | None:
        if self.selector is None:
            return None
        return StateJob(self.estimator, 'radius', group.index, group.complete_images(), self.radii)

    def warm_up_jobs(self) -> dict[str, EstimatorWarmUp]:
        return {'radius': EstimatorWarmUp(self.estimator)}

    # -- acceptance (render thread) ---------------------------------------------------------------
    def accept(self, result, group_index: int) -> None:
        with self.stage_times.stage('accept'):
            self._accept(result, group_index)
        record_job(self.stage_times, result)

    def _accept(self, result, group_index: int) -> None:
        if isinstance(result, ExposureResult):
            self.exposure.accept(result)
            self._recompose(set())
            return
        assert self.selector is not None  # radius results come from this formation's selector
        before = self.radii
        candidates = self.composition.radius.candidates(result.candidates, before, self.params.radius,
                                                        self.selector.px_scale)
        self.states.observe(candidates, group_index, result.source_index)
        after = self.radii
        changed = {p for p in after if after[p] != before[p]}
        for p in changed:
            self.flows.pop(p, None)
        for p, (radius, mesh) in result.meshes.items():
            if after[p] != radius:
                continue
            if mesh.accepted:
                self._mesh_trials[p] = mesh.flow
            elif p in self.flows:
                self.flows.pop(p)
                changed.add(p)
        self._recompose({c for o in self.bank.overlaps if o.index in changed for c in (o.left, o.right)})

    # -- rendering --------------------------------------------------------------------------------
    def _warp(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The cameras' partial warps, one camera a render thread."""
        shape = self.bank.grid.shape + images[0].shape[2:]
        buffers = self._buffers.setdefault(shape, [np.zeros(shape, np.uint8) for _ in range(self.n)])
        parallel_map(lambda k: self._warps[k].warp(images[k], buffers[k]), range(self.n), self.params.render_threads)
        return buffers

    def _warp_margins(self, images: Sequence[np.ndarray], warped: list[np.ndarray], seams: dict,
                      skip_recent: bool = False) -> None:
        """The margin strips the fusion reads because a seam came near its band edge; with
        `skip_recent` (degraded) not those warped within the last stale_strip_renders renders."""
        width, margin = self.bank.grid.width, self.fusion.read_margin
        stale = self.params.budget.stale_strip_renders
        for key, warp in self._margin_warps.items():
            p, camera = key
            if margin_needed(self.bank.overlaps[p], camera, seams[p].columns, width, self._band, margin):
                if skip_recent and self._renders - self._strip_warped.get(key, -stale - 1) <= stale:
                    self.budget.strips_skipped += 1
                    continue
                warp.warp(images[camera], warped[camera])
                self._strip_warped[key] = self._renders

    def _seam(self, tracker: SeamTracker, overlap, warped, layers, gains, adaptive: bool | None = None,
              reuse: bool = False, falloff: FalloffLevels | None = None):
        """The overlap's next seam path (`reuse`: its last path when still within the cost bound), on
        the layers times their gains and the fall-off correction `falloff`."""
        left, right = overlap.left, overlap.right
        gain_left, gain_right = (None if unit_gain(g) and falloff is None else g for g in (gains[left], gains[right]))
        corrections = (None, None) if falloff is None else tuple((falloff.levels[c], falloff.factors)
                                                                 for c in (left, right))
        if reuse:
            path = tracker.reuse(warped[left], warped[right], layers[left].valid, layers[right].valid,
                                 self.params.budget.seam_reuse_difference, gain_left, gain_right, *corrections)
            if path is not None:
                return path
        return tracker.update(warped[left], warped[right], layers[left].valid, layers[right].valid,
                              self.composition.seams.adaptive if adaptive is None else adaptive, gain_left, gain_right,
                              *corrections)

    def _timed_seam(self, overlap, warped, gains, adaptive: bool, reuse: bool):
        """_seam on a render thread, its pieces added to the render's stage details."""
        tracker = self.trackers[overlap.index]
        tracker.timings = {}
        path = self._seam(tracker, overlap, warped, self.layers, gains, adaptive, reuse, self._built.falloff)
        for name, seconds in tracker.timings.items():
            self.stage_times.add(f'seams.{name}', seconds)
        return path

    def _try_meshes(self, images: Sequence[np.ndarray], warped: list[np.ndarray], gains: np.ndarray) -> None:
        """Apply pending meshes; keep each only if the selected-path cost rises by <= 0.005 (tried
        on the render thread, once no layer build is pending)."""
        if self._dirty or (self.builds is not None and self.builds.busy):
            return
        for p, flow in list(self._mesh_trials.items()):
            del self._mesh_trials[p]
            overlap = self.bank.overlaps[p]
            trial_layers = list(self.layers)
            trial_layers[overlap.right] = compose_layer(self.bank, overlap.right, self.radii,
                                                        {**self.flows, p: flow}, self.params.bands)
            trial_warped = list(warped)
            trial_warped[overlap.right] = trial_layers[overlap.right].warp(images[overlap.right])
            without = self._seam(copy.deepcopy(self.trackers[p]), overlap, warped, self.layers, gains)
            with_mesh = self._seam(copy.deepcopy(self.trackers[p]), overlap, trial_warped, trial_layers, gains)
            if keep_mesh(with_mesh.cost, without.cost, self.params.mesh.keep_tolerance):
                self.flows[p] = flow
                warped[overlap.right][:] = trial_warped[overlap.right]
                self._install(self._build(set(), {}, trial_layers, self._built.levels))

    def render(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """The group's ERP; the stages are timed (stage_times) and, over the budget's deadline, the
        optional work is dropped in the order of core.formation.runtime.render_budget."""
        if len(images) != self.n:
            raise ValueError(f'expected {self.n} images, got {len(images)}')
        times, steps = self.stage_times, self.budget.steps(self._renders)
        times.begin()
        self._install_finished_build()
        with times.stage('warp'):
            warped = self._warp(images)
        gains = self.exposure.gains
        if self._mesh_trials:
            with times.stage('mesh'):
                self._try_meshes(images, warped, gains)
        adaptive = self.composition.seams.tries_wide(steps)
        if self.composition.seams.adaptive and not adaptive:
            self.budget.wide_tries_skipped += len(self.bank.overlaps)
        reuse = REUSE_SEAMS in steps
        with times.stage('seams'):
            paths = parallel_map(lambda o: self._timed_seam(o, warped, gains, adaptive, reuse), self.bank.overlaps,
                                 self.params.render_threads)
        if reuse:
            self.budget.seams_reused += sum(bool(np.isnan(path.objective)) for path in paths)
        seams = {o.index: path for o, path in zip(self.bank.overlaps, paths)}
        with times.stage('margin_strips'):
            self._warp_margins(images, warped, seams, SKIP_MARGIN_STRIPS in steps)
        self.last_render = RenderRecord(warped, tuple(self.layers), seams, gains)
        start = time.perf_counter()
        erp = self.fusion(warped, self._masks, seams, self.bank.overlaps,
                          [layer.weight for layer in self.layers], gains, out=np.empty_like(warped[0]),
                          falloff=self._built.falloff)
        times.add('low_band', self.fusion.low_band_s)
        times.add('fusion', time.perf_counter() - start - self.fusion.low_band_s)
        self._renders += 1
        self.budget.observe(times.end(), steps)
        return erp
