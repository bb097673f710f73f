"""`openpano evaluate`: every method on identical synthetic inputs, Table-3-style comparison.

Geometry is measured against the synthetic rig's true scene (`core.metrics`): the ERP distance
between the scene points the two unblended layers show in each overlap band, summarized as the
medians over frames of the per-frame median and P90. Jobs are waited for after every group, so
a candidate of group k is accepted at group k + 1 whatever the machine's speed.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.erp import ErpGrid
from openpano_ros.core.methods import METHODS, make_formation
from openpano_ros.core.metrics import (akaze_overlap_errors, frame_summary, seam_rgb_difference, sequence_summary,
                                      true_overlap_misalignment)
from openpano_ros.core.projection_bank import ProjectionBank
from openpano_ros.core.rig import load_camchain
from openpano_ros.core.scheduler import Group, ScheduledStitcher
from openpano_ros.core.seams import SeamPath
from openpano_ros.core.synthetic import SceneConfig, SyntheticScene, load_or_render_sequence
from openpano_ros.paths import default_calib


@dataclass
class MethodResult:
    name: str
    frames: list[tuple[float, float]] = field(default_factory=list)  # true geometry (median, P90)
    akaze: list[tuple[float, float]] = field(default_factory=list)  # mutual AKAZE (median, P90)
    seam_rgb: list[float] = field(default_factory=list)
    switches: int = 0
    last_erp: np.ndarray | None = None

    @property
    def summary(self) -> tuple[float, float]:
        return sequence_summary(self.frames)

    @property
    def akaze_summary(self) -> tuple[float, float]:
        return sequence_summary(self.akaze)


def straight_seams(bank: ProjectionBank) -> dict[int, SeamPath]:
    """Seams at the overlap centres, for methods without seam search."""
    height, width = bank.grid.shape
    return {o.index: SeamPath(np.full(height, int(np.floor(o.centre_column + 0.5)) % width, np.int32), 0, 0.0)
            for o in bank.overlaps}


def evaluate_synthetic(bank: ProjectionBank, scene: SyntheticScene, groups, methods, warmup: int = 1,
                       step: int = 2) -> dict[str, MethodResult]:
    """Run each method over the groups; score every group after `warmup`."""
    results = {}
    for name in methods:
        stitcher = ScheduledStitcher(make_formation(name, bank))
        result = MethodResult(name)
        try:
            for group in groups:
                output = stitcher.process(Group(group.stamp_ns, group.images))
                stitcher.wait_for_jobs()
                formation = stitcher.formation
                if output.group.index < warmup:
                    continue
                errors = true_overlap_misalignment(bank, formation.layers, scene, group.pose, step=step)
                result.frames.append(frame_summary(errors))
                result.akaze.append(frame_summary(akaze_overlap_errors(formation.last_warped, formation.layers, bank)))
                seams = formation.last_seams or straight_seams(bank)
                result.seam_rgb.append(seam_rgb_difference(formation.last_warped, formation.layers,
                                                           bank.overlaps, seams, formation.exposure.gains))
                result.last_erp = output.erp
            result.switches = len(getattr(stitcher.formation, 'events', []))
        finally:
            stitcher.close()
        results[name] = result
    return results


def _change(value: tuple[float, float], base: tuple[float, float] | None) -> str:
    if base is None:
        return ''
    return f'{100 * (value[0] / base[0] - 1):+.1f} % / {100 * (value[1] / base[1] - 1):+.1f} %'


def markdown_table(results: dict[str, MethodResult], reference: str = 'fixed_radius') -> str:
    """Table-3-style rows: AKAZE and true-geometry Med./P90 (px), seam RGB, switches, change vs reference."""
    lines = [f'| Method | AKAZE Med. | AKAZE P90 | True Med. | True P90 | S. RGB med. | Switches | '
             f'AKAZE vs {reference} | True vs {reference} |', '|---|---|---|---|---|---|---|---|---|']
    base = results.get(reference)
    for name, r in results.items():
        (am, ap), (tm, tp) = r.akaze_summary, r.summary
        lines.append(f'| {name} | {am:.2f} | {ap:.2f} | {tm:.2f} | {tp:.2f} | {np.nanmedian(r.seam_rgb):.2f} | '
                     f'{r.switches} | {_change(r.akaze_summary, base and base.akaze_summary)} | '
                     f'{_change(r.summary, base and base.summary)} |')
    return '\n'.join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser('evaluate', help='compare the methods on identical synthetic inputs')
    parser.add_argument('--synthetic', choices=['near', 'far'], default='near', help='synthetic scene')
    parser.add_argument('--calib', default=None, help='Kalibr camchain (default: the installed rig)')
    parser.add_argument('--out', default='openpano_eval', help='output folder for tables and ERPs')
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=list(METHODS))
    parser.add_argument('--groups', type=int, default=12, help='synthetic groups')
    parser.add_argument('--scale', type=float, default=0.5, help='image and ERP scale (1 = full resolution)')
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rig = load_camchain(args.calib or default_calib())
    if args.scale != 1:
        rig = rig.scaled(args.scale)
    grid = ErpGrid(int(round(1280 * args.scale)), int(round(640 * args.scale)))
    config = SceneConfig(kind=args.synthetic)
    print(f'rendering / loading {args.groups} synthetic {args.synthetic}-field groups ...', flush=True)
    groups = load_or_render_sequence(rig, config, args.groups)
    bank = ProjectionBank(rig, grid)
    results = evaluate_synthetic(bank, SyntheticScene(config), groups, args.methods)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(results)
    title = (f'Synthetic {args.synthetic}-field quality, {grid.width}x{grid.height} ERP, '
             f'{len(groups) - 1} scored groups (geometry against the true scene)')
    (out / f'quality_{args.synthetic}.md').write_text(f'{title}\n\n{table}\n')
    for name, r in results.items():
        if r.last_erp is not None:
            cv2.imwrite(str(out / f'erp_{args.synthetic}_{name}.png'), cv2.cvtColor(r.last_erp, cv2.COLOR_RGB2BGR))
    print(f'{title}\n\n{table}\n\nwritten to {out}/')
    return 0
