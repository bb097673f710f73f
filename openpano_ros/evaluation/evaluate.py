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
from pathlib import Path

import cv2

from openpano_ros.evaluation.baselines import BASELINES
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.formation.methods import METHODS
from openpano_ros.evaluation.metrics import (LineContinuity, pooled_continuity)
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.evaluation.scenes import scene_config
from openpano_ros.evaluation.synthetic import CLOSE_SCENE_KINDS, SyntheticGroup, SyntheticScene, load_or_render_sequence
from openpano_ros.paths import default_calib
from openpano_ros.evaluation.experiments import (TRUE_DEPTH, evaluate_baselines, evaluate_methods, read_bag_groups,
                                                temporal_ablation)
from openpano_ros.evaluation.figures import write_figures
from openpano_ros.evaluation.report import baseline_table, markdown_table, style_table, temporal_table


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
            groups = [Group(g.stamp_ns, [cv2.resize(im, (c.width, c.height), interpolation=cv2.INTER_AREA)
                                         for im, c in zip(g.images, rig.cameras)]) for g in groups]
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
    if scene is not None and all(isinstance(g, SyntheticGroup) and g.depth is not None for g in groups):
        methods.append(TRUE_DEPTH)
    results = evaluate_methods(bank, groups, methods, scene, args.warmup, figure_frames=figure_frames, line=line)
    truth = None
    if scene is not None and all(isinstance(g, SyntheticGroup) and g.erp is not None for g in groups):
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
