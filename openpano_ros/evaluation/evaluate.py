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

import argparse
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
from openpano_ros.sim import (
    CLOSE_SCENE_KINDS,
    PHOTOMETRY,
    SyntheticGroup,
    SyntheticScene,
    load_or_render_sequence,
)
from openpano_ros.sim.scenes import scene_config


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
    parser.add_argument('--photometric', default='none', choices=list(PHOTOMETRY),
                        help="synthetic: 'field' renders per-camera gains, vignetting and noise (default none)")
    parser.add_argument('--figure-frames', type=int, nargs='*', default=None,
                        help='group indices for overlay / seam figures (default: the last)')
    parser.add_argument('--no-ablation', action='store_true', help='skip the temporal-policy ablation')
    parser.add_argument('--no-poses', action='store_true',
                        help="synthetic: withhold the rig's poses (as a stitcher without navigation data)")
    parser.set_defaults(func=run)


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


def load_groups(args: argparse.Namespace, rig, grid: ErpGrid) -> tuple[str, str, list, SyntheticScene | None]:
    """(name, condition, groups, scene) of a bag (needs --calib) or a synthetic scene."""
    if args.bag:
        name = Path(args.bag).name.replace('.', '_') or 'bag'
        print(f'reading up to {args.groups} groups from {args.bag} ...', flush=True)
        groups = read_bag_groups(args.bag, args.calib, args.groups, args.stride, args.start)
        groups = [Group(g.stamp_ns, [im if im.shape[:2] == (c.height, c.width) else  # the rig at --scale
                                     cv2.resize(im, (c.width, c.height), interpolation=cv2.INTER_AREA)
                                     for im, c in zip(g.images, rig.cameras)]) for g in groups]
        if len(groups) <= args.warmup:
            raise ValueError(f'bag {args.bag}: only {len(groups)} complete groups (need more than --warmup)')
        return name, 'Recorded', groups, None
    kind = args.synthetic or 'near'
    config = scene_config(kind)
    print(f'rendering / loading {args.groups} synthetic {kind}-field groups (photometric {args.photometric}) ...',
          flush=True)
    groups = load_or_render_sequence(rig, config, args.groups, PHOTOMETRY[args.photometric], grid=grid)
    field = ', field photometry' if args.photometric == 'field' else ''
    return kind, f'{kind.capitalize()}-field (synthetic{field})', groups, SyntheticScene(config)


def evaluate(args: argparse.Namespace) -> Evaluation:
    """Every method (and the asked-for ablation and baselines) on the same groups."""
    if args.bag and not args.calib:
        raise ValueError('--bag needs --calib CAMCHAIN (the camchain names the camera topics)')
    scale = args.scale if args.scale is not None else (1.0 if args.bag else 0.5)
    rig = load_camchain(args.calib or default_calib())
    if scale != 1:
        rig = rig.scaled(scale)
    grid = ErpGrid(int(round(1280 * scale)), int(round(640 * scale)))
    name, condition, groups, scene = load_groups(args, rig, grid)
    bank = ProjectionBank(rig, grid)
    line = LineContinuity.for_bank(bank)
    figure_frames = args.figure_frames if args.figure_frames is not None else [len(groups) - 1]
    scored = len(groups) - args.warmup
    print(f'{len(args.methods)} methods on {scored} scored groups at {grid.width}x{grid.height} ...', flush=True)
    synthetic = scene is not None and all(isinstance(g, SyntheticGroup) for g in groups)
    references = [TRUE_DEPTH] + ([TRUE_DEPTH_CADENCE] if 'depth' in args.methods else [])
    methods = list(args.methods) + (references if synthetic and all(g.depth is not None for g in groups) else [])
    evaluation = Evaluation(name, condition, bank, scored,
                            evaluate_methods(bank, groups, methods, scene, args.warmup, figure_frames=figure_frames,
                                             line=line, poses=not args.no_poses), figure_frames)
    if synthetic and all(g.erp is not None for g in groups):
        evaluation.truth_continuity = pooled_continuity(u for g in groups[args.warmup:] for u in line.units(g.erp))
    if not args.no_ablation:
        print('temporal ablation ...', flush=True)
        evaluation.temporal = temporal_ablation(bank, groups, args.warmup, closed_loop='ours' in METHODS, line=line)
    if args.baselines is not None:
        names = args.baselines or list(BASELINES)
        print(f'external baselines {", ".join(names)} side by side with ours ...', flush=True)
        evaluation.baselines = evaluate_baselines(bank, groups, names, args.warmup, line=line)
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


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    evaluation = evaluate(args)
    sections = write_report(evaluation, out)
    print('\n\n'.join(sections))
    figures = len(list(out.glob(f'fig_*_{evaluation.name}*.png')))
    print(f'\nwritten to {out}/: {figures} figures, tables ' +
          ', '.join(p.name for p in sorted(out.glob(f'*_{evaluation.name}.md'))))
    return 0
