"""Markdown tables of the evaluation's result objects (quality, Table-4 style, temporal, baselines)."""
from __future__ import annotations

import math

from openpano_ros.core.pipeline.statistics import percentile
from openpano_ros.evaluation.experiments import LABEL, TRUE_DEPTH, BaselineResult, MethodResult, TemporalResult
from openpano_ros.evaluation.metrics import nan_median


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


def _ratio(value: float, base: float) -> str:
    return _fmt(value / base) if math.isfinite(value) and math.isfinite(base) and base > 0 else '--'


def _change(value: tuple[float, float], base: tuple[float, float] | None) -> str:
    if base is None or not all(math.isfinite(x) and x > 0 for x in base) or not all(map(math.isfinite, value)):
        return ''
    return f'{100 * (value[0] / base[0] - 1):+.1f} % / {100 * (value[1] / base[1] - 1):+.1f} %'


def markdown_table(results: dict[str, MethodResult], reference: str = 'fixed_radius',
                   truth_continuity: float | None = None) -> str:
    """Table-3-style rows: AKAZE Med./P90 (px), seam RGB, line continuity, true geometry, change vs reference."""
    synthetic = any(r.frames for r in results.values())
    header = ['Method', 'AKAZE Med.', 'AKAZE P90', 'S. RGB med.', 'Line cont. (%)', 'Tears (%)']
    if synthetic:
        header += ['True Med.', 'True P90', 'Flow P90', 'ERP err.', 'Depth err. (1/m)']
    header += ['Switches', 'Latency (ms)', f'AKAZE vs {reference}']
    truth = results.get(TRUE_DEPTH)
    if synthetic:
        header += [f'True vs {reference}'] + (['True P90 / true depth', 'Flow P90 / true depth'] if truth else [])
    base = results.get(reference)
    rows = []
    for name, r in results.items():
        (am, ap), (tm, tp) = r.akaze_summary, r.summary
        row = [LABEL.get(name, name), _fmt(am), _fmt(ap), _fmt(nan_median(r.seam_rgb)), _fmt(r.continuity, 1, 100),
               _fmt(nan_median(r.tears), 3, 100)]
        if synthetic:
            row += [_fmt(tm), _fmt(tp), _fmt(r.flow_summary[1]), _fmt(nan_median(r.erp_error)),
                    _fmt(nan_median(r.depth_error), 3)]
        row += [str(r.switches), _fmt(r.latency_ms, 1), _change(r.akaze_summary, base and base.akaze_summary)]
        if synthetic:
            row += [_change(r.summary, base and base.summary)]
            if truth:
                row += [_ratio(tp, truth.summary[1]), _ratio(r.flow_summary[1], truth.flow_summary[1])]
        rows.append(row)
    cols, lower = [1, 2, 3, 4, 5], [True, True, True, False, True]
    if synthetic:
        cols, lower = cols + [6, 7, 8, 9, 10], lower + [True] * 5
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
        p95 = percentile(r.latencies, 95) * 1e3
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
