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
- line continuity of the final ERP over four fixed seam bands (`evaluation.metrics.LineContinuity`);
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

from dataclasses import dataclass
from pathlib import Path

import cv2

from openpano_ros.core.formation.methods import METHODS
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.group import Group
from openpano_ros.evaluation.baselines import BASELINES
from openpano_ros.evaluation.experiments import (
    TRUE_DEPTH,
    TRUE_DEPTH_CADENCE,
    BaselineResult,
    MethodResult,
    TemporalResult,
    evaluate_baselines,
    evaluate_methods,
    read_bag_groups,
    temporal_ablation,
)
from openpano_ros.evaluation.figures import write_figures
from openpano_ros.evaluation.metrics import LineContinuity, pooled_continuity
from openpano_ros.evaluation.report import baseline_table, markdown_table, style_table, temporal_table
from openpano_ros.paths import default_calib
from openpano_ros.sim import PHOTOMETRY, SyntheticGroup, SyntheticScene, load_or_render_sequence
from openpano_ros.sim.scenes import scene_config


@dataclass(frozen=True)
class EvaluateOptions:
    """What `evaluate` runs on (the `openpano evaluate` flags, cli.evaluate)."""

    synthetic: str | None = None  # scene kind (None: near unless `bag`)
    bag: str | None = None  # recorded rosbag2 folder / ROS 1 bag (needs `calib`)
    calib: str | None = None  # Kalibr camchain (None: the installed rig)
    methods: tuple[str, ...] = tuple(METHODS)
    baselines: tuple[str, ...] | None = None  # external baselines (empty: all)
    groups: int = 12
    stride: int = 1  # bag: every stride-th group
    start: int = 0  # bag: groups skipped first
    scale: float | None = None  # image and ERP scale (None: 0.5 synthetic, 1 bag)
    warmup: int = 1  # unscored groups at the start
    photometric: str = 'none'
    figure_frames: tuple[int, ...] | None = None  # group indices for the figures (None: the last)
    no_ablation: bool = False
    no_poses: bool = False  # synthetic: the rig's poses withheld
    perturb_extrinsics_deg: float = 0.0  # the stitcher's camchain: every camera turned this much (the images: true)
    perturb_seed: int = 0  # of the turns' axes
    trigger_offsets_ms: tuple[float, ...] | None = None  # synthetic: per-camera trigger delays (None: the kind's)


@dataclass
class Evaluation:
    """What `openpano evaluate` measured, as result objects (the tables and figures are drawn from it)."""

    name: str  # scene kind or bag name, in the file names
    condition: str
    bank: ProjectionBank
    scored: int
    results: dict[str, MethodResult]
    figure_frames: list[int]
    truth_continuity: float | None = None  # line continuity of the true ERP (synthetic)
    temporal: TemporalResult | None = None
    baselines: dict[str, BaselineResult] | None = None


def load_groups(options: EvaluateOptions, rig, grid: ErpGrid) -> tuple[str, str, list, SyntheticScene | None]:
    """(name, condition, groups, scene) of a bag (needs --calib) or a synthetic scene."""
    if options.bag:
        name = Path(options.bag).name.replace('.', '_') or 'bag'
        print(f'reading up to {options.groups} groups from {options.bag} ...', flush=True)
        if options.calib is None:  # checked by the caller
            raise ValueError('a bag needs its calibration (--calib)')
        groups = read_bag_groups(options.bag, options.calib, options.groups, options.stride, options.start)
        groups = [Group(g.stamp_ns, [im if im.shape[:2] == (c.height, c.width) else  # the rig at --scale
                                     cv2.resize(im, (c.width, c.height), interpolation=cv2.INTER_AREA)
                                     for im, c in zip(g.complete_images(), rig.cameras)]) for g in groups]
        if len(groups) <= options.warmup:
            raise ValueError(f'bag {options.bag}: only {len(groups)} complete groups (need more than --warmup)')
        return name, 'Recorded', groups, None
    kind = options.synthetic or 'near'
    offsets = options.trigger_offsets_ms
    config = scene_config(kind, trigger_offsets_s=None if offsets is None else tuple(ms * 1e-3 for ms in offsets))
    print(f'rendering / loading {options.groups} synthetic {kind}-field groups (photometric {options.photometric}) ...',
          flush=True)
    groups = load_or_render_sequence(rig, config, options.groups, PHOTOMETRY[options.photometric], grid=grid)
    field = ', field photometry' if options.photometric == 'field' else ''
    return kind, f'{kind.capitalize()}-field (synthetic{field})', groups, SyntheticScene(config)


def evaluate(options: EvaluateOptions) -> Evaluation:
    """Every method (and the asked-for ablation and baselines) on the same groups."""
    if options.bag and not options.calib:
        raise ValueError('--bag needs --calib CAMCHAIN (the camchain names the camera topics)')
    scale = options.scale if options.scale is not None else (1.0 if options.bag else 0.5)
    rig = load_camchain(options.calib or default_calib())
    if scale != 1:
        rig = rig.scaled(scale)
    grid = ErpGrid(int(round(1280 * scale)), int(round(640 * scale)))
    name, condition, groups, scene = load_groups(options, rig, grid)
    if options.perturb_extrinsics_deg:  # the images of the true rig, stitched with a calibration slightly off
        degrees, seed = options.perturb_extrinsics_deg, options.perturb_seed
        rig = rig.rotations_perturbed(degrees, seed)
        name, condition = f'{name}_turned{degrees:g}', f'{condition}, camchain turned {degrees:g}° (seed {seed})'
    bank = ProjectionBank(rig, grid)
    line = LineContinuity.for_bank(bank)
    figure_frames = list(options.figure_frames) if options.figure_frames is not None else [len(groups) - 1]
    scored = len(groups) - options.warmup
    print(f'{len(options.methods)} methods on {scored} scored groups at {grid.width}x{grid.height} ...', flush=True)
    synthetic = scene is not None and all(isinstance(g, SyntheticGroup) for g in groups)
    references = [TRUE_DEPTH] + ([TRUE_DEPTH_CADENCE] if 'depth' in options.methods else [])
    methods = list(options.methods) + (references if synthetic and all(g.depth is not None for g in groups) else [])
    evaluation = Evaluation(name, condition, bank, scored,
                            evaluate_methods(bank, groups, methods, scene, options.warmup, figure_frames=figure_frames,
                                             line=line, poses=not options.no_poses), figure_frames)
    if synthetic and all(g.erp is not None for g in groups):
        evaluation.truth_continuity = pooled_continuity(u for g in groups[options.warmup:] for u in line.units(g.erp))
    if not options.no_ablation:
        print('temporal ablation ...', flush=True)
        evaluation.temporal = temporal_ablation(bank, groups, options.warmup, closed_loop='ours' in METHODS, line=line)
    if options.baselines is not None:
        names = options.baselines or list(BASELINES)
        print(f'external baselines {", ".join(names)} side by side with ours ...', flush=True)
        evaluation.baselines = evaluate_baselines(bank, groups, names, options.warmup, line=line)
    return evaluation


def write_report(evaluation: Evaluation, out: Path) -> list[str]:
    """The tables (markdown), figures and ERPs of an evaluation in `out`; returns the sections."""
    e, grid = evaluation, evaluation.bank.grid
    out.mkdir(parents=True, exist_ok=True)
    size = f'{grid.width}x{grid.height}'
    geometry = 'true scene and mutual AKAZE' if any(r.frames for r in e.results.values()) else 'mutual AKAZE'
    tables = [('quality', f'{e.condition} quality, {size} ERP, {e.scored} scored groups (geometry: {geometry}; '
                          f'medians over frames)', markdown_table(e.results, truth_continuity=e.truth_continuity)),
              ('style', f'{e.condition} quality, Table-4 style ({size}; medians of frame-level metrics)',
               style_table(e.results))]
    if e.temporal is not None:
        tables.append(('temporal', f'Temporal-policy ablation, {size}: the same radius scores of every retained '
                                   f'frame through each policy; ΔLine from Ours run closed-loop with each policy',
                       temporal_table(e.condition, e.temporal)))
    if e.baselines is not None:
        tables.append(('baselines', f'External baselines on the same calibrated 30 m layers ({e.condition}, {size}, '
                                    f'{e.scored} scored groups); latency per output measured in the same run, '
                                    f'Ours first each group', baseline_table(e.baselines)))
    sections = []
    for kind, title, table in tables:
        (out / f'{kind}_{e.name}.md').write_text(f'{title}\n\n{table}\n')
        sections.append(f'{title}\n\n{table}')
    erps = {**{k: r.last_erp for k, r in (e.baselines or {}).items() if k in BASELINES},
            **{k: r.last_erp for k, r in e.results.items()}}
    for method, erp in erps.items():
        if erp is not None:
            cv2.imwrite(str(out / f'erp_{e.name}_{method}.png'), cv2.cvtColor(erp, cv2.COLOR_RGB2BGR))
    write_figures(out, e.name, e.results, e.bank, e.figure_frames)
    return sections
