"""`openpano evaluate`: every method on identical inputs, the paper's tables and figures.

Inputs: a synthetic sequence (`--synthetic near|far`, with true scene geometry) or a recorded bag
(`--bag BAG --calib CAMCHAIN`). Every method runs through `ScheduledStitcher` with its jobs waited
for after every group, so a candidate of group k is accepted at group k + 1 whatever the
machine's speed (deterministic). Groups after `warmup` are scored:

- geometry: mutual AKAZE matches in the fixed bands of the unblended overlap layers (per-frame
  median, P90 and worst-overlap P90, summarized as medians over frames); on the synthetic rig
  also the true-scene misalignment, the error against the true ERP and the accepted radius
  against the true depth;
- seam colour: mean RGB difference and CIEDE2000 of the two layers along the seam paths;
- line continuity of the final ERP over four fixed seam bands (`core.metrics.LineContinuity`);
- temporal ablation (Table adaptive-state): the same per-frame radius scores through the three
  temporal policies, plus Ours run closed-loop with each policy for the line-continuity deltas;
- external baselines (`--baselines`, Table 7) on the same calibrated 30 m layers with Ours'
  exposure gains, Ours run side by side in the same loop for the latency ratio.

Written to `--out`: `quality_<scene>.md` (Table 3 style), `style_<scene>.md` (Table 4 style:
worst P90, CIEDE2000), `temporal_<scene>.md` (Table 5), `baselines_<scene>.md` (Table 7), and
PNG figures drawn with OpenCV: `fig_bars_<scene>.png`, `fig_overlap_<scene>_f<k>.png` (50/50
overlay of the two layers of each overlap band before blending, with AKAZE median / matches,
like the paper's Fig. 5), `fig_seams_<scene>_<method>_f<k>.png` (seam paths on the ERP), and the
ERPs of the last scored group.
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from openpano_ros.evaluation.baselines import BASELINES, LABELS, BaselineUnavailable, make_baseline
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, rounded_column, scaled_px
from openpano_ros.core.formation.formations import FormationParams
from openpano_ros.core.formation.methods import METHODS, make_formation
from openpano_ros.evaluation.metrics import (LineContinuity, UnitCount, akaze_overlap_errors, band_rows, frame_summary,
                                      nan_median, policy_ablation, pooled_continuity,
                                      radius_depth_error, replay_policies, seam_colour_differences,
                                      sequence_summary, true_overlap_misalignment, worst_overlap_p90)
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.assembly import assemble
from openpano_ros.core.pipeline.scheduler import Group
from openpano_ros.core.formation.seams import straight_seams
from openpano_ros.core.formation.depth_alignment import TrueDepthFormation
from openpano_ros.evaluation.scenes import scene_config
from openpano_ros.evaluation.synthetic import CLOSE_SCENE_KINDS, SyntheticScene, load_or_render_sequence
from openpano_ros.paths import default_calib

LABEL = {'fixed_feather': 'Fixed Feather', 'fixed_radius': 'Fixed Radius', 'global_radius': 'Global Radius',
         'per_seam': 'Per-seam', 'ours': 'Ours', 'depth': 'Depth', 'true_depth': 'True depth (reference)'}
TRUE_DEPTH = 'true_depth'  # reference row on synthetic scenes: each layer's bands at the scene's true depth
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
    akaze: list[tuple[float, float]] = field(default_factory=list)  # mutual AKAZE (median, P90)
    worst_p90: list[float] = field(default_factory=list)  # per frame, largest overlap AKAZE P90
    seam_rgb: list[float] = field(default_factory=list)
    ciede: list[float] = field(default_factory=list)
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


def evaluation_pipeline(bank: ProjectionBank, method: str, formation_params: FormationParams | None = None):
    """The stitcher assembly every entry point uses, for `method` on `bank`; state jobs in the
    worker thread (the evaluation waits for each one, so the results do not depend on timing)."""
    settings = {'method': method, 'erp_width': bank.grid.width, 'erp_height': bank.grid.height,
                'vertical_span_deg': float(np.degrees(bank.grid.vertical_span)), 'job_runner': 'thread'}
    return assemble(settings, rig=bank.rig, bank=bank, formation_params=formation_params)


def evaluate_methods(bank: ProjectionBank, groups, methods, scene: SyntheticScene | None = None,
                     warmup: int = 1, step: int = 2, figure_frames=(), params: dict | None = None,
                     line: LineContinuity | None = None, lines_only: bool = False) -> dict[str, MethodResult]:
    """Run each method over the groups and score every group after `warmup`.

    `params` maps a result name to (method, FormationParams) for variants (the temporal ablation);
    `lines_only` skips everything but line continuity and latency.
    """
    line = line or LineContinuity.for_bank(bank)
    runs = {name: (name, None) for name in methods}
    runs.update(params or {})
    results = {}
    for result_name, (method, formation_params) in runs.items():
        pipeline = evaluation_pipeline(bank, 'depth' if method == TRUE_DEPTH else method, formation_params)
        if method == TRUE_DEPTH:
            pipeline.routing.swap(TrueDepthFormation(bank, pipeline.formation_params))
        stitcher = pipeline.scheduler
        result = MethodResult(result_name)
        try:
            for k, group in enumerate(groups):
                if method == TRUE_DEPTH:
                    pipeline.routing.formation.set_true_depth(group.depth)
                output = stitcher.process(Group(group.stamp_ns, group.images))
                stitcher.wait_for_jobs()
                formation = pipeline.routing.formation
                if output.group.index < warmup:
                    continue
                result.latencies.append(output.latency_s)
                result.lines.append(line.units(output.erp))
                result.last_erp = output.erp
                if lines_only:
                    continue
                record = formation.last_render
                gains = record.gains  # None where the warped layers carry them
                pose = getattr(group, 'pose', None)
                if scene is not None and pose is not None:
                    errors = true_overlap_misalignment(bank, record.layers, scene, pose, step=step)
                    result.frames.append(frame_summary(errors))
                akaze = akaze_overlap_errors(record.warped, record.layers, bank)
                result.akaze.append(frame_summary(akaze))
                result.worst_p90.append(worst_overlap_p90(akaze))
                seams = record.seams or straight_seams(bank.overlaps, *bank.grid.shape)
                rgb, de = seam_colour_differences(record.warped, record.layers, bank.overlaps, seams, gains)
                result.seam_rgb.append(rgb)
                result.ciede.append(de)
                if getattr(group, 'erp', None) is not None:
                    result.erp_error.append(true_erp_error(output.erp, group.erp, bank.grid))
                if getattr(group, 'depth', None) is not None:
                    radii = formation.state()['radii']
                    depth = radius_depth_error(radii, bank, group.depth)
                    result.depth_error.append(float(np.mean(list(depth.values()))) if depth else math.nan)
                result.overlays[k] = overlay_bands(bank, record.warped, gains, akaze)
                if k in figure_frames:
                    result.seam_views[k] = (output.erp.copy(), {p: np.array(s.columns) for p, s in seams.items()})
            result.events = list(pipeline.routing.formation.events)
            result.switches = len(result.events)
        finally:
            pipeline.close()
        results[result_name] = result
    return results


def evaluate_synthetic(bank: ProjectionBank, scene: SyntheticScene, groups, methods, warmup: int = 1,
                       step: int = 2, **kwargs) -> dict[str, MethodResult]:
    """`evaluate_methods` with the synthetic scene's true geometry."""
    return evaluate_methods(bank, groups, methods, scene, warmup, step, **kwargs)


# ---------------------------------------------------------------------------- temporal ablation
@dataclass
class TemporalResult:
    ablation: object  # core.metrics.PolicyAblation
    continuity: dict[str, float]  # closed-loop Ours with each policy: pooled line continuity


def temporal_ablation(bank: ProjectionBank, groups, warmup: int = 1, closed_loop: bool = True,
                      line: LineContinuity | None = None) -> TemporalResult:
    """Table adaptive-state: per retained frame (every group after warmup) the radius scores of
    every overlap, replayed through immediate / two_confirmation / ours."""
    formation = make_formation('per_seam', bank)
    stream = []
    for k, group in enumerate(groups):
        if k < warmup:
            continue
        result = formation.radius_job(Group(group.stamp_ns, group.images, index=k))()
        stream.append((k, result.candidates))
    rp = formation.params.radius
    scale = formation.selector.px_scale
    replayed = replay_policies(stream, [o.index for o in bank.overlaps], rp.min_improvement_px * scale,
                               rp.min_photometric_improvement)
    continuity = {}
    if closed_loop:
        variants = {f'ours[{p}]': ('ours', FormationParams(temporal_policy=p))
                    for p in ('immediate', 'two_confirmation', 'ours')}
        runs = evaluate_methods(bank, groups, [], warmup=warmup, params=variants, line=line, lines_only=True)
        continuity = {name[5:-1]: r.continuity for name, r in runs.items()}
    return TemporalResult(policy_ablation(replayed), continuity)


# ---------------------------------------------------------------------------- external baselines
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


def evaluate_baselines(bank: ProjectionBank, groups, names, warmup: int = 1, ours: str = 'ours',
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
        for k, group in enumerate(groups):
            output = stitcher.process(Group(group.stamp_ns, group.images))
            stitcher.wait_for_jobs()
            if output.group.index < warmup:
                continue
            formation, mine = pipeline.routing.formation, results[ours]
            gains = np.array(formation.state()['gains'], np.float64)
            mine.latencies.append(output.latency_s)
            mine.lines.append(line.units(output.erp))
            record = formation.last_render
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
            getattr(composer, 'close', lambda: None)()
    return results


# ---------------------------------------------------------------------------- tables
def _fmt(value: float, digits: int = 2, scale: float = 1.0) -> str:
    return '--' if value is None or not math.isfinite(value) else f'{value * scale:.{digits}f}'


def _mark_best(rows: list[list[str]], columns: list[int], lower: list[bool]) -> None:
    """Bold the best value of each listed column (ties share)."""
    for col, low in zip(columns, lower):
        values = []
        for row in rows:
            try:
                values.append(float(row[col]))
            except ValueError:
                values.append(math.nan)
        finite = [v for v in values if math.isfinite(v)]
        if not finite:
            continue
        best = min(finite) if low else max(finite)
        for row, v in zip(rows, values):
            if math.isfinite(v) and abs(v - best) < 1e-9:
                row[col] = f'**{row[col]}**'


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(r) + ' |' for r in rows]
    return '\n'.join(lines)


def _change(value: tuple[float, float], base: tuple[float, float] | None) -> str:
    if base is None or not all(math.isfinite(x) and x > 0 for x in base) or not all(map(math.isfinite, value)):
        return ''
    return f'{100 * (value[0] / base[0] - 1):+.1f} % / {100 * (value[1] / base[1] - 1):+.1f} %'


def markdown_table(results: dict[str, MethodResult], reference: str = 'fixed_radius',
                   truth_continuity: float | None = None) -> str:
    """Table-3-style rows: AKAZE Med./P90 (px), seam RGB, line continuity, true geometry, change vs reference."""
    synthetic = any(r.frames for r in results.values())
    header = ['Method', 'AKAZE Med.', 'AKAZE P90', 'S. RGB med.', 'Line cont. (%)']
    if synthetic:
        header += ['True Med.', 'True P90', 'ERP err.', 'Depth err. (1/m)']
    header += ['Switches', 'Latency (ms)', f'AKAZE vs {reference}']
    truth = results.get(TRUE_DEPTH)
    if synthetic:
        header += [f'True vs {reference}'] + (['True P90 / true depth'] if truth else [])
    base = results.get(reference)
    rows = []
    for name, r in results.items():
        (am, ap), (tm, tp) = r.akaze_summary, r.summary
        row = [LABEL.get(name, name), _fmt(am), _fmt(ap), _fmt(nan_median(r.seam_rgb)), _fmt(r.continuity, 1, 100)]
        if synthetic:
            row += [_fmt(tm), _fmt(tp), _fmt(nan_median(r.erp_error)), _fmt(nan_median(r.depth_error), 3)]
        row += [str(r.switches), _fmt(r.latency_ms, 1), _change(r.akaze_summary, base and base.akaze_summary)]
        if synthetic:
            row += [_change(r.summary, base and base.summary)]
            if truth:
                row += [_fmt(tp / truth.summary[1]) if truth.summary[1] > 0 else '--']
        rows.append(row)
    cols, lower = [1, 2, 3, 4], [True, True, True, False]
    if synthetic:
        cols, lower = cols + [5, 6, 7, 8], lower + [True] * 4
    _mark_best(rows, cols, lower)
    text = _table(header, rows)
    if truth_continuity is not None:
        text += f'\n\nLine continuity of the true ERP (ceiling of this scene): {_fmt(truth_continuity, 1, 100)} %'
    return text


def style_table(results: dict[str, MethodResult]) -> str:
    """Table-4-style rows: Med., P90, worst-overlap P90, seam RGB, CIEDE2000 (medians over frames)."""
    rows = []
    for name, r in results.items():
        am, ap = r.akaze_summary
        rows.append([LABEL.get(name, name), _fmt(am), _fmt(ap), _fmt(nan_median(r.worst_p90)),
                     _fmt(nan_median(r.seam_rgb)), _fmt(nan_median(r.ciede), 3)])
    _mark_best(rows, [1, 2, 3, 4, 5], [True] * 5)
    return _table(['Method', 'Med.', 'P90', 'Worst P90', 'S. RGB med.', 'CIEDE2000'], rows)


def temporal_table(condition: str, t: TemporalResult) -> str:
    """Table-5-style row: switches per policy, suppression, accelerated / confirmed, line deltas."""
    a = t.ablation
    imm, two, ours = a.switches.get('immediate', 0), a.switches.get('two_confirmation', 0), a.switches.get('ours', 0)
    c = t.continuity
    delta = '--'
    if c and all(math.isfinite(c.get(p, math.nan)) for p in ('immediate', 'two_confirmation', 'ours')):
        delta = f'{100 * (c["ours"] - c["immediate"]):+.2f}/{100 * (c["ours"] - c["two_confirmation"]):+.2f}'
    row = [condition, str(two), str(imm), str(ours), _fmt(a.suppression, 1), f'{a.accelerated}/{a.confirmed}',
           _fmt(a.accelerated_fraction, 1, 100), delta, str(a.opportunities)]
    return _table(['Condition', 'Two sw.', 'Imm. sw.', 'Ours sw.', 'Supp. (%)', 'Acc./Conf.', 'Acc. (%)',
                   'ΔLine I/T (pp)', 'Opportunities'], [row])


def baseline_table(results: dict[str, BaselineResult], ours: str = 'ours') -> str:
    """Table-7-style rows: frames missed, line continuity, seam RGB / CIEDE2000, latency and ratio to Ours."""
    base = results[ours].latency_ms if ours in results else math.nan
    rows, notes = [], []
    for name, r in results.items():
        if r.note.startswith('skipped'):
            rows.append([r.label, '--', '--', '--', '--', '--', '--', '--'])
            notes.append(f'{r.label}: {r.note}')
            continue
        p95 = float(np.percentile(r.latencies, 95) * 1e3) if r.latencies else math.nan
        ratio = r.latency_ms / base if math.isfinite(base) and base > 0 else math.nan
        rows.append([r.label, str(r.missed), _fmt(r.continuity, 2, 100), _fmt(nan_median(r.seam_rgb)),
                     _fmt(nan_median(r.ciede), 3), _fmt(r.latency_ms, 1), _fmt(p95, 1),
                     'x1.00' if name == ours else f'x{_fmt(ratio, 2)}'])
        if r.note:
            notes.append(f'{r.label}: last failure: {r.note}')
    _mark_best(rows, [2, 3, 4], [False, True, True])
    text = _table(['Method', 'Frames missed', 'Line continuity (%)', 'Seam RGB', 'CIEDE2000',
                   'Latency med. (ms)', 'Latency P95 (ms)', 'Latency vs Ours'], rows)
    return text + ''.join(f'\n\n- {n}' for n in notes)


# ---------------------------------------------------------------------------- figures (OpenCV)
def _text(image, text, org, scale=0.45, colour=(20, 20, 20), thickness=1):
    cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def bar_panel(title: str, values: dict[str, float], size=(360, 260), fmt='{:.2f}') -> np.ndarray:
    """One bar chart (BGR uint8): a bar per method, value above, name below."""
    w, h = size
    panel = np.full((h, w, 3), 255, np.uint8)
    _text(panel, title, (8, 18), 0.5)
    names = list(values)
    finite = [v for v in values.values() if math.isfinite(v)]
    top = max(finite) if finite and max(finite) > 0 else 1.0
    base_y, plot_h = h - 40, h - 80
    slot = (w - 20) / max(len(names), 1)
    palette = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
               (194, 119, 227), (127, 127, 127)]
    for i, name in enumerate(names):
        v = values[name]
        x0 = int(10 + i * slot + slot * 0.15)
        x1 = int(10 + (i + 1) * slot - slot * 0.15)
        if math.isfinite(v):
            y = int(base_y - plot_h * max(v, 0) / top)
            cv2.rectangle(panel, (x0, y), (x1, base_y), palette[i % len(palette)], -1)
            _text(panel, fmt.format(v), (x0, y - 4), 0.38)
        _text(panel, LABEL.get(name, name)[:12], (x0 - 2, base_y + 16), 0.33)
    cv2.line(panel, (8, base_y), (w - 8, base_y), (0, 0, 0), 1)
    return panel


def bars_figure(results: dict[str, MethodResult]) -> np.ndarray:
    panels = [bar_panel('AKAZE median (px)', {n: r.akaze_summary[0] for n, r in results.items()}),
              bar_panel('AKAZE P90 (px)', {n: r.akaze_summary[1] for n, r in results.items()}),
              bar_panel('Seam RGB', {n: nan_median(r.seam_rgb) for n, r in results.items()}),
              bar_panel('Line continuity (%)', {n: 100 * r.continuity for n, r in results.items()}, fmt='{:.1f}')]
    if any(r.frames for r in results.values()):
        panels.append(bar_panel('True misalignment median (px)', {n: r.summary[0] for n, r in results.items()}))
    return np.hstack(panels)


def overlap_figure(results: dict[str, MethodResult], frame: int, zoom: int = 2) -> np.ndarray | None:
    """Rows: methods; columns: overlaps; each cell the 50/50 overlay of the band before blending."""
    rows = []
    for name, r in results.items():
        cells = r.overlays.get(frame)
        if not cells:
            continue
        row = []
        for image, label in cells:
            big = cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2BGR), None, fx=zoom, fy=zoom,
                             interpolation=cv2.INTER_NEAREST)
            cv2.rectangle(big, (0, 0), (big.shape[1], 18), (255, 255, 255), -1)
            _text(big, label, (3, 13), 0.4)
            row.append(cv2.copyMakeBorder(big, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=(255, 255, 255)))
        strip = np.hstack(row)
        head = np.full((strip.shape[0], 110, 3), 255, np.uint8)
        _text(head, LABEL.get(name, name), (4, strip.shape[0] // 2), 0.45)
        rows.append(np.hstack([head, strip]))
    return np.vstack(rows) if rows else None


def seams_figure(erp: np.ndarray, seams: dict[int, np.ndarray], bank: ProjectionBank, title: str) -> np.ndarray:
    """The ERP (BGR) with each seam path as a polyline (split at the wrap) and the fixed bands."""
    image = cv2.cvtColor(erp, cv2.COLOR_RGB2BGR).copy()
    width = bank.grid.width
    colours = [(0, 0, 255), (0, 200, 0), (255, 0, 0), (0, 200, 255)]
    half = int(round(scaled_px(OVERLAY_HALF_PX, width)))
    for k, overlap in enumerate(bank.overlaps):
        c = rounded_column(overlap.centre_column)
        for x in ((c - half) % width, (c + half) % width):
            cv2.line(image, (x, 0), (x, image.shape[0] - 1), (200, 200, 200), 1)
        cols = seams.get(overlap.index)
        if cols is None:
            continue
        pts = np.stack([cols, np.arange(len(cols))], 1).astype(np.int32)
        breaks = np.flatnonzero(np.abs(np.diff(cols.astype(np.int64))) > width // 2) + 1
        for piece in np.split(pts, breaks):
            if len(piece) > 1:
                cv2.polylines(image, [piece.reshape(-1, 1, 2)], False, colours[k % 4], 1, cv2.LINE_AA)
    cv2.rectangle(image, (0, 0), (min(image.shape[1], 9 * len(title) + 10), 20), (255, 255, 255), -1)
    _text(image, title, (4, 15), 0.45)
    return image


def write_figures(out: Path, scene: str, results: dict[str, MethodResult], bank: ProjectionBank,
                  figure_frames) -> list[Path]:
    written = []

    def save(path: Path, image: np.ndarray) -> None:
        cv2.imwrite(str(path), image)
        written.append(path)
    save(out / f'fig_bars_{scene}.png', bars_figure(results))
    frames = set(figure_frames)
    reference = results.get('fixed_radius') or next(iter(results.values()), None)
    if reference and reference.overlays:
        # the frame where the fixed 30 m layers are most misaligned (like the paper's examples)
        scored = sorted(reference.overlays)
        worst = max(zip(scored, reference.akaze), key=lambda x: x[1][1] if math.isfinite(x[1][1]) else -1)[0]
        frames.add(worst)
    for frame in sorted(frames):
        figure = overlap_figure(results, frame)
        if figure is not None:
            save(out / f'fig_overlap_{scene}_f{frame}.png', figure)
        for name, r in results.items():
            if frame in r.seam_views:
                erp, seams = r.seam_views[frame]
                save(out / f'fig_seams_{scene}_{name}_f{frame}.png',
                     seams_figure(erp, seams, bank, f'{LABEL.get(name, name)}, group {frame}'))
    return written


# ---------------------------------------------------------------------------- inputs
def read_bag_groups(bag: str, calib: str, max_groups: int, stride: int = 1, start: int = 0) -> list:
    """Complete image groups of the camchain's topics from a bag (every `stride`-th, at most `max_groups`)."""
    from openpano_ros.ros import bag_io
    topics = bag_io.camchain_topics(calib)
    groups = []
    with bag_io.open_bag(bag) as reader:
        connections = bag_io.resolve_camera_connections(reader, topics, bag)
        for k, g in enumerate(bag_io.iter_image_groups(reader, topics, connections)):
            if k < start or (k - start) % stride:
                continue
            groups.append(SimpleNamespace(stamp_ns=g.stamp_ns, images=list(g.images)))
            if len(groups) >= max_groups:
                break
    return groups


# ---------------------------------------------------------------------------- command
def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser('evaluate', help='compare the methods (and external baselines) on identical inputs')
    source = parser.add_mutually_exclusive_group()
    source.add_argument('--synthetic', choices=['near', 'far', *CLOSE_SCENE_KINDS], default=None,
                        help='synthetic scene (default near)')
    source.add_argument('--bag', default=None, help='recorded rosbag2 folder / ROS 1 bag (needs --calib)')
    parser.add_argument('--calib', default=None, help='Kalibr camchain (default: the installed rig)')
    parser.add_argument('--out', default='openpano_eval', help='output folder for tables, figures and ERPs')
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=list(METHODS))
    parser.add_argument('--baselines', nargs='*', default=None, choices=list(BASELINES),
                        help='also run external baselines (no names: all)')
    parser.add_argument('--groups', type=int, default=12, help='groups to evaluate')
    parser.add_argument('--stride', type=int, default=1, help='bag: use every stride-th group')
    parser.add_argument('--start', type=int, default=0, help='bag: skip this many groups first')
    parser.add_argument('--scale', type=float, default=None,
                        help='image and ERP scale (default 0.5 synthetic, 1 bag; ERP 1280x640 at 1)')
    parser.add_argument('--warmup', type=int, default=1, help='unscored groups at the start')
    parser.add_argument('--figure-frames', type=int, nargs='*', default=None,
                        help='group indices for overlay / seam figures (default: the last)')
    parser.add_argument('--no-ablation', action='store_true', help='skip the temporal-policy ablation')
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.bag and not args.calib:
        raise ValueError('--bag needs --calib CAMCHAIN (the camchain names the camera topics)')
    scale = args.scale if args.scale is not None else (1.0 if args.bag else 0.5)
    calib = args.calib or default_calib()
    rig = load_camchain(calib)
    if scale != 1:
        rig = rig.scaled(scale)
    grid = ErpGrid(int(round(1280 * scale)), int(round(640 * scale)))
    scene = None
    if args.bag:
        name = Path(args.bag).name.replace('.', '_') or 'bag'
        print(f'reading up to {args.groups} groups from {args.bag} ...', flush=True)
        groups = read_bag_groups(args.bag, calib, args.groups, args.stride, args.start)
        if scale != 1:
            groups = [SimpleNamespace(stamp_ns=g.stamp_ns, images=[cv2.resize(im, (c.width, c.height),
                                                                               interpolation=cv2.INTER_AREA)
                                                                    for im, c in zip(g.images, rig.cameras)])
                      for g in groups]
        if len(groups) <= args.warmup:
            raise ValueError(f'bag {args.bag}: only {len(groups)} complete groups (need more than --warmup)')
        condition = 'Recorded'
    else:
        kind = args.synthetic or 'near'
        name, condition = kind, f'{kind.capitalize()}-field (synthetic)'
        config = scene_config(kind)
        print(f'rendering / loading {args.groups} synthetic {kind}-field groups ...', flush=True)
        groups = load_or_render_sequence(rig, config, args.groups, grid=grid)
        scene = SyntheticScene(config)
    bank = ProjectionBank(rig, grid)
    line = LineContinuity.for_bank(bank)
    last = len(groups) - 1
    figure_frames = args.figure_frames if args.figure_frames is not None else [last]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scored = len(groups) - args.warmup
    print(f'{len(args.methods)} methods on {scored} scored groups at {grid.width}x{grid.height} ...', flush=True)
    methods = list(args.methods)
    if scene is not None and all(getattr(g, 'depth', None) is not None for g in groups):
        methods.append(TRUE_DEPTH)
    results = evaluate_methods(bank, groups, methods, scene, args.warmup, figure_frames=figure_frames, line=line)
    truth = None
    if scene is not None and all(getattr(g, 'erp', None) is not None for g in groups):
        truth = pooled_continuity(u for g in groups[args.warmup:] for u in line.units(g.erp))
    geometry = 'true scene and mutual AKAZE' if scene is not None else 'mutual AKAZE'
    sections = []
    title = (f'{condition} quality, {grid.width}x{grid.height} ERP, {scored} scored groups '
             f'(geometry: {geometry}; medians over frames)')
    table = markdown_table(results, truth_continuity=truth)
    (out / f'quality_{name}.md').write_text(f'{title}\n\n{table}\n')
    sections.append(f'{title}\n\n{table}')
    style_title = f'{condition} quality, Table-4 style ({grid.width}x{grid.height}; medians of frame-level metrics)'
    style = style_table(results)
    (out / f'style_{name}.md').write_text(f'{style_title}\n\n{style}\n')
    sections.append(f'{style_title}\n\n{style}')
    if not args.no_ablation:
        print('temporal ablation ...', flush=True)
        t = temporal_ablation(bank, groups, args.warmup, closed_loop='ours' in METHODS, line=line)
        t_title = (f'Temporal-policy ablation, {grid.width}x{grid.height}: the same radius scores of every '
                   f'retained frame through each policy; ΔLine from Ours run closed-loop with each policy')
        t_table = temporal_table(condition, t)
        (out / f'temporal_{name}.md').write_text(f'{t_title}\n\n{t_table}\n')
        sections.append(f'{t_title}\n\n{t_table}')
    if args.baselines is not None:
        names = args.baselines or list(BASELINES)
        print(f'external baselines {", ".join(names)} side by side with ours ...', flush=True)
        b = evaluate_baselines(bank, groups, names, args.warmup, line=line)
        b_title = (f'External baselines on the same calibrated 30 m layers ({condition}, {grid.width}x{grid.height}, '
                   f'{scored} scored groups); latency per output measured in the same run, Ours first each group')
        b_table = baseline_table(b)
        (out / f'baselines_{name}.md').write_text(f'{b_title}\n\n{b_table}\n')
        sections.append(f'{b_title}\n\n{b_table}')
        for bname, r in b.items():
            if r.last_erp is not None and bname in BASELINES:
                cv2.imwrite(str(out / f'erp_{name}_{bname}.png'), cv2.cvtColor(r.last_erp, cv2.COLOR_RGB2BGR))
    figures = write_figures(out, name, results, bank, figure_frames)
    for mname, r in results.items():
        if r.last_erp is not None:
            cv2.imwrite(str(out / f'erp_{name}_{mname}.png'), cv2.cvtColor(r.last_erp, cv2.COLOR_RGB2BGR))
    print('\n\n'.join(sections))
    print(f'\nwritten to {out}/: {len(figures)} figures, tables ' +
          ', '.join(p.name for p in sorted(out.glob(f'*_{name}.md'))))
    return 0
