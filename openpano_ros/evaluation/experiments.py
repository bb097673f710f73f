"""The evaluation's experiments: every method on identical inputs through the one stitcher assembly
(state jobs waited for after each group, so results do not depend on machine speed), the
temporal-policy ablation and the external baselines on the same layers; results as objects."""
from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.state import RadiusResult
from openpano_ros.core.formation.methods import make_formation
from openpano_ros.core.formation.methods.seam import SeamFormation
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.protocol import Formation, RenderRecord
from openpano_ros.core.formation.render.seams import straight_seams
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.navigation.rig_poses import mounting_from_setting
from openpano_ros.core.pipeline.assembly import assemble
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.settings import OFFLINE_SCHEDULE, SETTINGS
from openpano_ros.evaluation.baselines import LABELS, BaselineUnavailable, make_baseline
from openpano_ros.evaluation.metrics import (
    LineContinuity,
    PolicyAblation,
    UnitCount,
    akaze_overlap_errors,
    band_rows,
    frame_summary,
    nan_median,
    policy_ablation,
    pooled_continuity,
    radius_depth_error,
    replay_policies,
    seam_colour_differences,
    sequence_summary,
    tear_share,
    true_erp_flow_misalignment,
    true_overlap_misalignment,
    worst_overlap_p90,
)
from openpano_ros.evaluation.references import CadenceTrueDepthFormation, TrueDepthFormation
from openpano_ros.sim import STAMP0_NS, SyntheticGroup, SyntheticScene

LABEL = {'fixed_feather': 'Fixed Feather', 'fixed_radius': 'Fixed Radius', 'global_radius': 'Global Radius',
         'per_seam': 'Per-seam', 'ours': 'Ours', 'depth': 'Depth', 'true_depth': 'True depth (reference)',
         'true_depth_cadence': 'True depth at depth\'s cadence'}
TRUE_DEPTH = 'true_depth'  # reference row on synthetic scenes: each layer's bands at the scene's true depth
TRUE_DEPTH_CADENCE = 'true_depth_cadence'  # `depth` with its estimates replaced by their source group's true depth
REFERENCES = {TRUE_DEPTH: TrueDepthFormation, TRUE_DEPTH_CADENCE: CadenceTrueDepthFormation}

OVERLAY_HALF_PX = 72.0  # overlay band half-width at W = 1280 (the geometry band)


class _ContinuityAndLatency:
    """Summaries shared by method and baseline results (fields `lines`, `latencies`)."""

    lines: list
    latencies: list

    @property
    def continuity(self) -> float:
        """Pooled line continuity (fraction) over every scored frame and band."""
        return pooled_continuity(u for frame in self.lines for u in frame)

    @property
    def latency_ms(self) -> float:
        return nan_median(self.latencies) * 1e3


@dataclass
class MethodResult(_ContinuityAndLatency):
    name: str
    frames: list[tuple[float, float]] = field(default_factory=list)  # true geometry (median, P90)
    flow: list[tuple[float, float]] = field(default_factory=list)  # flow from the true ERP (median, P90)
    akaze: list[tuple[float, float]] = field(default_factory=list)  # mutual AKAZE (median, P90)
    worst_p90: list[float] = field(default_factory=list)  # per frame, largest overlap AKAZE P90
    seam_rgb: list[float] = field(default_factory=list)
    ciede: list[float] = field(default_factory=list)
    tears: list[float] = field(default_factory=list)  # per frame, share of band pixels that tear (metrics.tears)
    lines: list[list[UnitCount]] = field(default_factory=list)  # per frame, one unit per band
    erp_error: list[float] = field(default_factory=list)  # mean |ERP - true ERP| (synthetic)
    depth_error: list[float] = field(default_factory=list)  # mean |1/r - 1/d| over overlaps (1/m)
    latencies: list[float] = field(default_factory=list)  # s per group (render, jobs waited for)
    switches: int = 0
    events: list = field(default_factory=list)
    last_erp: np.ndarray | None = None
    overlays: dict[int, list[tuple[np.ndarray, str]]] = field(default_factory=dict)  # group -> per overlap
    seam_views: dict[int, tuple[np.ndarray, dict[int, np.ndarray]]] = field(default_factory=dict)

    @property
    def summary(self) -> tuple[float, float]:
        return sequence_summary(self.frames)

    @property
    def akaze_summary(self) -> tuple[float, float]:
        return sequence_summary(self.akaze)

    @property
    def flow_summary(self) -> tuple[float, float]:
        return sequence_summary(self.flow)


def overlay_bands(bank: ProjectionBank, warped, gains, errors) -> list[tuple[np.ndarray, str]]:
    """Per overlap: 50/50 overlay of the two layers in the band (times `gains`, None: already
    corrected), label."""
    width = bank.grid.width
    rows = band_rows(bank.grid, 60.0)
    out = []
    for o in bank.overlaps:
        cols = band_columns(o.centre_column, scaled_px(OVERLAY_HALF_PX, width), width)
        gain_left, gain_right = (1.0, 1.0) if gains is None else (gains[o.left], gains[o.right])
        left = warped[o.left][np.ix_(rows, cols)].astype(np.float32) * np.asarray(gain_left, np.float32)
        right = warped[o.right][np.ix_(rows, cols)].astype(np.float32) * np.asarray(gain_right, np.float32)
        mix = cv2.addWeighted(np.clip(left, 0, 255).astype(np.uint8), 0.5,
                              np.clip(right, 0, 255).astype(np.uint8), 0.5, 0)
        e = errors.get(o.index, np.zeros(0))
        out.append((mix, f'{np.median(e):.1f}px n={e.size}' if e.size else 'n=0'))
    return out


def true_erp_error(erp: np.ndarray, truth: np.ndarray, grid: ErpGrid) -> float:
    rows = band_rows(grid, 60.0)
    return float(np.abs(erp[rows].astype(np.float32) - truth[rows].astype(np.float32)).mean())


def rendered(formation: Formation) -> RenderRecord:
    """The record of the render the formation just made."""
    if formation.last_render is None:
        raise RuntimeError(f'{type(formation).__name__} recorded no render')
    return formation.last_render


def evaluation_pipeline(bank: ProjectionBank, method: str, formation_params: FormationParams | None = None):
    """The stitcher assembly every entry point uses, for `method` on `bank`; state jobs in the
    worker thread, on the offline schedule (core.pipeline.settings.OFFLINE_SCHEDULE: the evaluation waits
    for each job, so results do not depend on the machine's speed)."""
    settings = {'method': method, 'erp_width': bank.grid.width, 'erp_height': bank.grid.height,
                'vertical_span_deg': float(np.degrees(bank.grid.vertical_span)), 'job_runner': 'thread',
                **OFFLINE_SCHEDULE}
    return assemble(settings, rig=bank.rig, bank=bank, formation_params=formation_params)


def evaluate_methods(bank: ProjectionBank, groups, methods, scene: SyntheticScene | None = None,
                     warmup: int = 1, step: int = 2, figure_frames=(), params: dict | None = None,
                     line: LineContinuity | None = None, lines_only: bool = False,
                     poses: bool = True) -> dict[str, MethodResult]:
    """Run each method over the groups and score every group after `warmup`.

    `params` maps a result name to (method, FormationParams) for variants (the temporal ablation);
    `lines_only` skips everything but line continuity and latency; `poses` False withholds the
    groups' rig poses (a stitcher without navigation data).
    """
    line = line or LineContinuity.for_bank(bank)
    runs = {name: (name, None) for name in methods}
    runs.update(params or {})
    results = {}
    for result_name, (method, formation_params) in runs.items():
        pipeline = evaluation_pipeline(bank, 'depth' if method in REFERENCES else method, formation_params)
        reference = REFERENCES[method](bank, pipeline.formation_params) if method in REFERENCES else None
        if reference is not None:
            pipeline.routing.swap(reference)
        stitcher = pipeline.scheduler
        result = MethodResult(result_name)
        try:
            for k, group in enumerate(groups):
                if reference is not None:  # the routing's formation since the swap
                    reference.set_true_depth(group.depth)
                output = stitcher.process(Group(group.stamp_ns, group.images, pose=group.pose if poses else None))
                stitcher.wait_for_jobs()
                formation = pipeline.routing
                if output.group.index < warmup:
                    continue
                result.latencies.append(output.latency_s)
                result.lines.append(line.units(output.erp))
                result.last_erp = output.erp
                if lines_only:
                    continue
                record = rendered(formation)
                gains = record.gains  # None where the warped layers carry them
                truth = group if isinstance(group, SyntheticGroup) else None
                if scene is not None and truth is not None and truth.pose is not None:
                    at = scene.at((truth.stamp_ns - STAMP0_NS) * 1e-9)  # moving people where they are now
                    errors = true_overlap_misalignment(bank, record.layers, at, truth.pose, step=step)
                    result.frames.append(frame_summary(errors))
                akaze = akaze_overlap_errors(record.warped, record.layers, bank)
                result.akaze.append(frame_summary(akaze))
                result.worst_p90.append(worst_overlap_p90(akaze))
                seams = record.seams or straight_seams(bank.overlaps, *bank.grid.shape)
                rgb, de = seam_colour_differences(record.warped, record.layers, bank.overlaps, seams, gains)
                result.seam_rgb.append(rgb)
                result.ciede.append(de)
                result.tears.append(tear_share(record.layers, group.images, bank))
                if truth is not None and truth.erp is not None:
                    result.erp_error.append(true_erp_error(output.erp, truth.erp, bank.grid))
                    flow = true_erp_flow_misalignment(output.erp, truth.erp, bank, record.layers)
                    result.flow.append(frame_summary(flow))
                if truth is not None and truth.depth is not None:
                    radii = formation.state()['radii']
                    depth = radius_depth_error(radii, bank, truth.depth)
                    result.depth_error.append(float(np.mean(list(depth.values()))) if depth else math.nan)
                result.overlays[k] = overlay_bands(bank, record.warped, gains, akaze)
                if k in figure_frames:
                    result.seam_views[k] = (output.erp.copy(), {p: np.array(s.columns) for p, s in seams.items()})
            result.events = list(pipeline.routing.events)
            result.switches = len(result.events)
        finally:
            pipeline.close()
        results[result_name] = result
    return results


def evaluate_synthetic(bank: ProjectionBank, scene: SyntheticScene, groups, methods, warmup: int = 1,
                       step: int = 2, **kwargs) -> dict[str, MethodResult]:
    """`evaluate_methods` with the synthetic scene's true geometry."""
    return evaluate_methods(bank, groups, methods, scene, warmup, step, **kwargs)


@dataclass
class TemporalResult:
    ablation: PolicyAblation
    continuity: dict[str, float]  # closed-loop Ours with each policy: pooled line continuity


def temporal_ablation(bank: ProjectionBank, groups, warmup: int = 1, closed_loop: bool = True,
                      line: LineContinuity | None = None) -> TemporalResult:
    """Table adaptive-state: per retained frame (every group after warmup) the radius scores of
    every overlap, replayed through immediate / two_confirmation / ours."""
    formation = make_formation('per_seam', bank)
    if not isinstance(formation, SeamFormation):
        raise TypeError(f'per_seam is a {type(formation).__name__}, not a SeamFormation')
    selector = formation.selector
    if selector is None:
        raise TypeError('per_seam has no radius selector')
    stream = []
    for k, group in enumerate(groups):
        if k < warmup:
            continue
        job = formation.radius_job(Group(group.stamp_ns, group.images, index=k))
        result = job() if job is not None else None
        if not isinstance(result, RadiusResult):
            raise TypeError(f'per_seam gave no radius result for group {k}')
        stream.append((k, result.candidates))
    rp = formation.params.radius
    scale = selector.px_scale
    replayed = replay_policies(stream, [o.index for o in bank.overlaps], rp.min_improvement_px * scale,
                               rp.min_photometric_improvement)
    continuity = {}
    if closed_loop:
        variants = {f'ours[{p}]': ('ours', FormationParams(temporal_policy=p))
                    for p in ('immediate', 'two_confirmation', 'ours')}
        runs = evaluate_methods(bank, groups, [], warmup=warmup, params=variants, line=line, lines_only=True)
        continuity = {name[5:-1]: r.continuity for name, r in runs.items()}
    return TemporalResult(policy_ablation(replayed), continuity)


@dataclass
class BaselineResult(_ContinuityAndLatency):
    name: str
    label: str
    note: str = ''
    missed: int = 0
    lines: list[list[UnitCount]] = field(default_factory=list)
    seam_rgb: list[float] = field(default_factory=list)
    ciede: list[float] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    last_erp: np.ndarray | None = None


def evaluate_baselines(bank: ProjectionBank, groups, names: Sequence[str], warmup: int = 1, ours: str = 'ours',
                       line: LineContinuity | None = None) -> dict[str, BaselineResult]:
    """Ours and each baseline side by side on every group: Ours renders first (its exposure
    gains are handed to the baselines), then each baseline composes the same 30 m layers."""
    line = line or LineContinuity.for_bank(bank)
    results: dict[str, BaselineResult] = {ours: BaselineResult(ours, f'{LABEL.get(ours, ours)} (this pipeline)')}
    composers = {}
    for name in names:
        results[name] = BaselineResult(name, LABELS.get(name, name))
        try:
            composers[name] = make_baseline(name, bank)
        except BaselineUnavailable as exc:
            results[name].note = f'skipped: {exc}'
    pipeline = evaluation_pipeline(bank, ours)
    stitcher = pipeline.scheduler
    try:
        for group in groups:
            output = stitcher.process(Group(group.stamp_ns, group.images))
            stitcher.wait_for_jobs()
            if output.group.index < warmup:
                continue
            formation, mine = pipeline.routing, results[ours]
            gains = np.array(formation.state()['gains'], np.float64)
            mine.latencies.append(output.latency_s)
            mine.lines.append(line.units(output.erp))
            record = rendered(formation)
            seams = record.seams or straight_seams(bank.overlaps, *bank.grid.shape)
            rgb, de = seam_colour_differences(record.warped, record.layers, bank.overlaps, seams, record.gains)
            mine.seam_rgb.append(rgb)
            mine.ciede.append(de)
            mine.last_erp = output.erp
            for name, composer in composers.items():
                r = results[name]
                try:
                    start = time.perf_counter()
                    erp = composer.render(group.images, gains)
                    r.latencies.append(time.perf_counter() - start)
                except Exception as exc:  # a failed composition is a missed frame
                    r.missed += 1
                    r.note = f'{type(exc).__name__}: {exc}'[:120]
                    continue
                r.lines.append(line.units(erp))
                # the layers the baseline composed already carry the gains
                rgb, de = seam_colour_differences(composer.last_warped, composer.layers, bank.overlaps,
                                                  composer.last_seams)
                r.seam_rgb.append(rgb)
                r.ciede.append(de)
                r.last_erp = erp
    finally:
        pipeline.close()
        for composer in composers.values():
            composer.close()
    return results


def read_bag_groups(bag: str, calib: str, max_groups: int, stride: int = 1, start: int = 0) -> list[Group]:
    """Complete image groups of the camchain's topics from a bag (every `stride`-th, at most `max_groups`),
    each with the rig's pose where the bag records the stitcher's default `pose_topic`."""
    from openpano_ros.ros import bag_groups, bag_io
    topics = bag_io.camchain_topics(calib)
    track, _ = bag_io.read_pose_track(bag, SETTINGS['pose_topic'].default,
                                      mounting_from_setting(SETTINGS['rig_mounting'].default, 'rig_mounting'))
    groups = []
    with bag_io.open_bag(bag) as reader:
        connections = bag_io.resolve_camera_connections(reader, topics, bag)
        for k, g in enumerate(bag_groups.iter_image_groups(reader, topics, connections)):
            if k < start or (k - start) % stride:
                continue
            assert g.stamp_ns is not None  # a bag group has the synchronizer's stamp
            g.pose = track.at(g.stamp_ns)
            groups.append(g)
            if len(groups) >= max_groups:
                break
    return groups
