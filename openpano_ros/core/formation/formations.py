"""ERP formation state and per-group rendering for the method presets (see core.formation.methods).

A formation renders every group from its own images with the latest accepted state and
creates the background jobs the scheduler runs: jobs read only their group's images and the
read-only projection bank, and return results tagged with their source-group index; the
formation accepts them on the render side.

Longer than most modules (~460 lines): the two formation families share the state handling
(jobs, acceptance, exposure) that is written once here.
"""
from __future__ import annotations

import copy
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px
from openpano_ros.core.formation.depth_field import DepthParams
from openpano_ros.core.formation.exposure import ExposureCompensator, ExposureParams
from openpano_ros.core.formation.feather import FixedFeather
from openpano_ros.core.formation.fusion import FusionParams, TwoBandFusion
from openpano_ros.core.formation.layer_builds import LayerBuilds
from openpano_ros.core.pipeline.job_process import PortableJob
from openpano_ros.core.formation.local_mesh import MeshParams, MeshResult, fit_overlap_mesh, keep_mesh
from openpano_ros.core.formation.overlap_bands import BandParams, compose_layer
from openpano_ros.core.formation.partial_warp import PartialWarp, margin_needed, needed_masks
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, Layer, ProjectionBank
from openpano_ros.core.formation.radius_selection import RadiusCandidate, RadiusParams, RadiusSelector, pooled_candidate
from openpano_ros.core.formation.render_budget import (REUSE_SEAMS, SKIP_MARGIN_STRIPS, SKIP_WIDE_SEAM, BudgetParams,
                                                        RenderBudget)
from openpano_ros.core.formation.render_threads import parallel_map
from openpano_ros.core.formation.stage_times import StageTimes
from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.formation.seams import SeamParams, SeamTracker, apply_gain, seam_cost
from openpano_ros.core.formation.temporal_policy import AcceptEvent, RadiusStates

GAIN_TOLERANCE = 0.005  # gains closer to 1 than this are not applied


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
    render_threads: int = 2  # threads one render may use (core.formation.render_threads; same output)
    budget: BudgetParams = field(default_factory=BudgetParams)  # degradation over the deadline (render_budget)
    depth: DepthParams = field(default_factory=DepthParams)  # method `depth` (core.formation.depth_field)
    background_builds: bool = False  # accepted layers built off the render thread (core.formation.layer_builds)

    def __post_init__(self) -> None:
        if self.render_threads < 1:
            raise ValueError(f'render_threads must be >= 1, got {self.render_threads}')


@dataclass(frozen=True)
class ExposureResult:
    source_index: int
    log_gains: np.ndarray | None
    cpu_s: float = float('nan')  # CPU seconds of the job (its thread)


def unit_gain(gain: np.ndarray) -> bool:
    """A gain this close to 1 is not worth a pass over the pixels."""
    return bool(np.all(np.abs(np.asarray(gain) - 1.0) < GAIN_TOLERANCE))


def apply_gains(layers: Sequence[np.ndarray], gains: np.ndarray) -> None:
    """Multiply each uint8 layer in place by its per-channel gain (saturating; a table lookup)."""
    for layer, gain in zip(layers, gains):
        if unit_gain(gain):
            continue
        apply_gain(layer, float(np.mean(gain)) if layer.ndim == 2 else gain, dst=layer)


@dataclass(frozen=True)
class MethodSpec:
    """What distinguishes the seam-based presets."""

    radius_mode: str  # 'fixed' (30 m) | 'global' (one radius) | 'per_overlap'
    adaptive_seams: bool = False  # try B_s = 72 and 120
    mesh: bool = False  # gated local mesh


@dataclass(frozen=True)
class RadiusResult:
    """A radius job's output: candidates per overlap (and meshes at the proposed radii)."""

    source_index: int
    candidates: dict[int, RadiusCandidate]
    meshes: dict[int, tuple[float, MeshResult]]
    cpu_s: float = float('nan')  # CPU seconds of the job (its thread)


class StateEstimator:
    """A formation's background estimations from one group's images and the read-only bank:
    radius candidates (with meshes) and exposure log gains. It pickles as its recipe (rig, grid,
    radii, parameters), so a job process rebuilds (and keeps) an equal one."""

    def __init__(self, bank: ProjectionBank, params: FormationParams, spec: MethodSpec | None = None) -> None:
        self.bank, self.params, self.spec = bank, params, spec
        self.compensator = ExposureCompensator(bank, params.static_gains, params.exposure)
        self.selector = None
        if spec is not None and spec.radius_mode != 'fixed':
            self.selector = RadiusSelector(bank.rig, bank, params.radius,
                                           cost_fn=partial(seam_cost, params=params.seams.scaled_to(bank.grid.width)))
            self.selector.prepare()

    def __reduce__(self):
        bank = self.bank
        return rebuilt_estimator, (bank.rig, bank.grid, tuple(bank.radii), bank.cache_dir, self.params, self.spec)

    def radius(self, images: Sequence[np.ndarray], current: dict[int, float], index: int) -> RadiusResult:
        candidates = self.selector.estimate(list(images), current, source_group=index)
        meshes = {}
        if self.spec.mesh:
            height, width = self.bank.grid.shape
            half = scaled_px(self.params.bands.half_width_px, width)
            for overlap in self.bank.overlaps:
                candidate = candidates[overlap.index]
                if candidate.source != 'features' or candidate.matches is None:
                    continue
                band = band_columns(overlap.centre_column, half, width)
                meshes[overlap.index] = (candidate.radius, fit_overlap_mesh(
                    candidate.matches, candidate.radius, band, height, width, self.params.mesh))
        return RadiusResult(index, candidates, meshes)

    def exposure(self, images: Sequence[np.ndarray], index: int) -> ExposureResult:
        return ExposureResult(index, self.compensator.estimate(list(images)))


_ESTIMATORS: OrderedDict = OrderedDict()  # what a job process rebuilt, most recent last
KEPT_ESTIMATORS = 2  # per cache: a method change keeps the previous method's estimator too


def kept(cache: OrderedDict, key, make):
    """`cache[key]`, made by `make()` when missing; the cache keeps the KEPT_ESTIMATORS most recent."""
    if key not in cache:
        cache[key] = make()
        while len(cache) > KEPT_ESTIMATORS:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return cache[key]


def rebuilt_estimator(rig: Rig, grid: ErpGrid, radii: tuple[float, ...], cache_dir, params: FormationParams,
                      spec: MethodSpec | None) -> StateEstimator:
    """The estimator of this recipe, built once per process (methods on one bank share it)."""
    def make() -> StateEstimator:
        bank = next((e.bank for e in _ESTIMATORS.values()
                     if (e.bank.rig.fingerprint, e.bank.grid, tuple(e.bank.radii)) == (rig.fingerprint, grid, radii)),
                    None)
        return StateEstimator(bank or ProjectionBank(rig, grid, radii, cache_dir), params, spec)
    return kept(_ESTIMATORS, (rig.fingerprint, grid, radii, params, spec), make)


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


class ExposureState:
    """Accepted exposure gains shared by all methods (measured by the formation's StateEstimator)."""

    def __init__(self, estimator: StateEstimator) -> None:
        self.estimator = estimator
        self.compensator = estimator.compensator

    def job(self, group: Group) -> StateJob:
        return StateJob(self.estimator, 'exposure', group.index, tuple(group.images))

    def accept(self, result: ExposureResult) -> None:
        self.compensator.update(result.log_gains)

    @property
    def gains(self) -> np.ndarray:
        return self.compensator.gains


@dataclass(frozen=True)
class RenderRecord:
    """What the last render used, for evaluation (references, no copies): each camera's warped
    layer, the layers (remaps and masks), the seam path per overlap (empty without seams) and the
    gains still to apply to the warped layers (None where they carry them already)."""

    warped: Sequence[np.ndarray]
    layers: Sequence[Layer]
    seams: dict
    gains: np.ndarray | None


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
            apply_gains(layers, self.exposure.gains)
        self.last_render = RenderRecord(layers, self.layers, {}, None)
        with times.stage('blend'):
            erp = self.feather.blend(layers)
        times.end()
        return erp

    def radius_job(self, group: Group):
        return None

    def exposure_job(self, group: Group):
        return self.exposure.job(group)

    def depth_job(self, group: Group):
        return None

    def transport_job(self, group: Group):
        return None

    def warm_up_jobs(self) -> dict[str, EstimatorWarmUp]:
        return {'exposure': EstimatorWarmUp(self.exposure.estimator)}

    def accept(self, result, group_index: int) -> None:
        if isinstance(result, ExposureResult):
            with self.stage_times.stage('accept'):
                self.exposure.accept(result)
            record_job(self.stage_times, result)

    def state(self) -> dict:
        """Accepted state for diagnostics: radius per overlap (m) and gains per camera."""
        return {'radii': {o.index: BASE_RADIUS_M for o in self.bank.overlaps}, 'gains': self.exposure.gains.tolist()}


@dataclass(frozen=True)
class LayerSet:
    """Layers of one accepted state and their partial warps (cores; margin strips by (overlap, camera))."""

    layers: list[Layer]
    warps: list[PartialWarp]
    margin_warps: dict[tuple[int, int], PartialWarp]


class SeamFormation:
    """Seam-controlled two-band fusion over overlap-band layers (fixed_radius ... ours)."""

    def __init__(self, bank: ProjectionBank, params: FormationParams, spec: MethodSpec) -> None:
        self.bank, self.params, self.spec = bank, params, spec
        self.n = len(bank.rig)
        self.estimator = StateEstimator(bank, params, spec)
        self.exposure = ExposureState(self.estimator)
        width = bank.grid.width
        self.fusion = TwoBandFusion(bank.grid, self.n, params.fusion.scaled_to(width), threads=params.render_threads)
        seams = params.seams.scaled_to(width)
        self.trackers = {o.index: SeamTracker.for_overlap(o, width, seams) for o in bank.overlaps}
        keys = [-1] if spec.radius_mode == 'global' else [o.index for o in bank.overlaps]
        self.states = RadiusStates(params.temporal_policy, keys)
        self.selector = self.estimator.selector
        self.flows: dict[int, np.ndarray] = {}  # accepted mesh flows per overlap
        self._mesh_trials: dict[int, np.ndarray] = {}
        self.layers: list[Layer] = [bank.base(i) for i in range(self.n)]
        self._band = max(t.band_half_width(spec.adaptive_seams) for t in self.trackers.values())
        self._dirty: set[int] = set()  # cameras whose accepted state changed since their layer was built
        self.builds: LayerBuilds[LayerSet] | None = LayerBuilds() if params.background_builds else None
        self._install(self._build(set(), {}, self.layers))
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
        accepted = self.states.radii
        if self.spec.radius_mode == 'global':
            return {o.index: accepted[-1] for o in self.bank.overlaps}
        return accepted

    @property
    def events(self) -> list[AcceptEvent]:
        """Every accepted radius switch (for the temporal-policy ablation)."""
        return self.states.events

    def state(self) -> dict:
        return {'radii': self.radii, 'gains': self.exposure.gains.tolist(), 'meshes': sorted(self.flows)}

    # -- layers of the accepted state (inline, or off the render thread: core.formation.layer_builds)
    def _snapshot(self) -> dict:
        """What the layers are composed from, copied on the render thread: radii and kept meshes."""
        return {'radii': dict(self.radii), 'flows': dict(self.flows)}

    def _compose(self, camera: int, state: dict) -> Layer:
        return compose_layer(self.bank, camera, state['radii'], state['flows'], self.params.bands)

    def _build(self, cameras: set[int], state: dict, base: Sequence[Layer]) -> LayerSet:
        """`base` with the layers of `cameras` composed from `state`, and the partial warps of them all:
        cores and margin strips (core.formation.partial_warp)."""
        layers = [self._compose(c, state) if c in cameras else layer for c, layer in enumerate(base)]
        cores, strips = needed_masks(self.bank.overlaps, [layer.valid for layer in layers], self._band,
                                     self.fusion.read_margin)
        return LayerSet(layers, [PartialWarp(layer, mask) for layer, mask in zip(layers, cores)],
                        {key: PartialWarp(layers[key[1]], mask) for key, mask in strips.items()})

    def _install(self, built: LayerSet) -> None:
        self.layers, self._warps, self._margin_warps = built.layers, built.warps, built.margin_warps
        self._strip_warped = {}

    def _recompose(self, cameras: set[int]) -> None:
        """Rebuild the layers of `cameras` from the accepted state: at once, or on the build thread
        (installed by a later render's `_install_finished_build`)."""
        self._dirty |= cameras
        if not self._dirty:
            return
        if self.builds is None:
            cameras, self._dirty = self._dirty, set()
            self._install(self._build(cameras, self._snapshot(), self.layers))
        elif not self.builds.busy:
            cameras, self._dirty = self._dirty, set()
            self.builds.start(partial(self._build, cameras, self._snapshot(), tuple(self.layers)))

    def _install_finished_build(self) -> None:
        """Render start: install a finished background build, then build what was accepted meanwhile."""
        built = self.builds.take() if self.builds is not None else None
        if built is not None:
            self._install(built)
            self.stage_times.job('build', self.builds.last_cpu_s)
            self._recompose(set())

    # -- jobs (worker thread) ---------------------------------------------------------------------
    def radius_job(self, group: Group) -> StateJob | None:
        if self.selector is None:
            return None
        return StateJob(self.estimator, 'radius', group.index, tuple(group.images), self.radii)

    def exposure_job(self, group: Group):
        return self.exposure.job(group)

    def depth_job(self, group: Group):
        return None

    def transport_job(self, group: Group):
        return None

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
            return
        before = self.radii
        if self.spec.radius_mode == 'global':
            candidate = pooled_candidate(result.candidates, before[0] if before else BASE_RADIUS_M,
                                         self.params.radius, self.selector.px_scale)
            self.states.observe({-1: candidate}, group_index, result.source_index)
        else:
            self.states.observe(result.candidates, group_index, result.source_index)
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
        shape = self.bank.grid.shape + images[0].shape[2:]
        buffers = self._buffers.setdefault(shape, [np.zeros(shape, np.uint8) for _ in range(self.n)])
        for warp, image, out in zip(self._warps, images, buffers):
            warp.warp(image, out)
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
              reuse: bool = False):
        """The overlap's next seam path (`reuse`: its last path when still within the cost bound)."""
        left, right = overlap.left, overlap.right
        gain_left, gain_right = (None if unit_gain(g) else g for g in (gains[left], gains[right]))
        if reuse:
            path = tracker.reuse(warped[left], warped[right], layers[left].valid, layers[right].valid,
                                 self.params.budget.seam_reuse_difference, gain_left, gain_right)
            if path is not None:
                return path
        return tracker.update(warped[left], warped[right], layers[left].valid, layers[right].valid,
                              self.spec.adaptive_seams if adaptive is None else adaptive, gain_left, gain_right)

    def _timed_seam(self, overlap, warped, gains, adaptive: bool, reuse: bool):
        """_seam on a render thread, its pieces added to the render's stage details."""
        tracker = self.trackers[overlap.index]
        tracker.timings = {}
        path = self._seam(tracker, overlap, warped, self.layers, gains, adaptive, reuse)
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
                self._install(self._build(set(), {}, trial_layers))

    def render(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """The group's ERP; the stages are timed (stage_times) and, over the budget's deadline, the
        optional work is dropped in the order of core.formation.render_budget."""
        if len(images) != self.n:
            raise ValueError(f'expected {self.n} images, got {len(images)}')
        times, steps = self.stage_times, self.budget.steps()
        times.begin()
        self._install_finished_build()
        with times.stage('warp'):
            warped = self._warp(images)
        gains = self.exposure.gains
        if self._mesh_trials:
            with times.stage('mesh'):
                self._try_meshes(images, warped, gains)
        adaptive = self.spec.adaptive_seams and SKIP_WIDE_SEAM not in steps
        if self.spec.adaptive_seams and not adaptive:
            self.budget.wide_tries_skipped += len(self.bank.overlaps)
        reuse = REUSE_SEAMS in steps
        with times.stage('seams'):
            paths = parallel_map(lambda o: self._timed_seam(o, warped, gains, adaptive, reuse), self.bank.overlaps,
                                 self.params.render_threads)
        if reuse:
            self.budget.seams_reused += sum(np.isnan(path.objective) for path in paths)
        seams = {o.index: path for o, path in zip(self.bank.overlaps, paths)}
        with times.stage('margin_strips'):
            self._warp_margins(images, warped, seams, SKIP_MARGIN_STRIPS in steps)
        self.last_render = RenderRecord(warped, tuple(self.layers), seams, gains)
        start = time.perf_counter()
        erp = self.fusion(warped, [layer.valid for layer in self.layers], seams, self.bank.overlaps,
                          [layer.weight for layer in self.layers], gains, out=np.empty_like(warped[0]))
        times.add('low_band', self.fusion.low_band_s)
        times.add('fusion', time.perf_counter() - start - self.fusion.low_band_s)
        self._renders += 1
        self.budget.observe(times.end(), steps)
        return erp
