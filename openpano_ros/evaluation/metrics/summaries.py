"""Per-frame and per-sequence summaries of per-overlap errors.

- `frame_summary` / `sequence_summary`: per-frame median and P90, summarized by their medians.
- `worst_overlap_p90`: the largest per-overlap P90 of one frame (Table cross-site "Worst P90").
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np


def worst_overlap_p90(errors: Mapping[int, np.ndarray], min_matches: int = 1) -> float:
    """Largest P90 over the overlaps of one frame with at least `min_matches` matches (NaN if none)."""
    p90 = [float(np.percentile(e, 90)) for e in errors.values() if e.size >= max(1, min_matches)]
    return max(p90) if p90 else float('nan')


def frame_summary(errors: Mapping[int, np.ndarray]) -> tuple[float, float]:
    """Median and P90 of one frame's errors pooled over the overlaps."""
    pooled = np.concatenate([e for e in errors.values() if e.size] or [np.zeros(0)])
    if not pooled.size:
        return float('nan'), float('nan')
    return float(np.median(pooled)), float(np.percentile(pooled, 90))


def sequence_summary(frames: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """Medians over frames of the per-frame median and P90 (the paper's summary)."""
    values = np.array(frames, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(values).any():
        return float('nan'), float('nan')
    return float(np.nanmedian(values[:, 0])), float(np.nanmedian(values[:, 1]))


def nan_median(values: Iterable[float]) -> float:
    """Median of the finite values (NaN when there are none)."""
    v = np.asarray(list(values), dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float('nan')
