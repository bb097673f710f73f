"""Figures of the evaluation (OpenCV drawing): metric bars, 50/50 overlap overlays, seam paths."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import rounded_column, scaled_px
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.evaluation.experiments import LABEL, OVERLAY_HALF_PX, MethodResult
from openpano_ros.evaluation.metrics import nan_median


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
