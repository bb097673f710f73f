"""Line continuity across the seams.

- `LineContinuity`: final-ERP line continuity across four fixed seam bands (definition in the
  class docstring), `pooled_continuity` / `per_output_continuity` pool its unit counts.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.radius import gray
from openpano_ros.core.geometry.erp import rounded_column, scaled_px
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.evaluation.metrics.alignment import band_rows


@dataclass(frozen=True)
class LineParams:
    """Line-continuity settings; pixel values are at W = 1280 and scale with the ERP width.

    The band is fixed at the overlap centre (the same columns for every method, so counts compare
    across methods); a method whose seam lies elsewhere is judged on what it renders there.
    """

    band_half_px: float = 24.0  # fixed seam band: overlap centre column +- this
    margin_px: float = 48.0  # side zones left and right of the band
    approach_px: float = 24.0  # a structure reaches at least this far past a band edge into a side zone
    beyond_px: float = 8.0  # preserved: it also reaches this far past the other band edge
    min_length_px: float = 16.0  # shortest LSD segment that counts
    max_angle_deg: float = 60.0  # steepest segment (from horizontal) that can cross a vertical seam
    angle_tol_deg: float = 8.0  # continuation: direction difference of consecutive pieces
    offset_tol_px: float = 3.0  # continuation: perpendicular offset of the facing endpoints
    max_gap_px: float = 24.0  # continuation: largest horizontal gap between consecutive pieces
    max_elevation_deg: float = 60.0


@dataclass(frozen=True)
class UnitCount:
    """One seam-frame unit: pooled counts of one fixed seam band in one final ERP."""

    overlap: int
    structures: int
    preserved: int

    @property
    def continuity(self) -> float:
        return self.preserved / self.structures if self.structures else float('nan')


class LineContinuity:
    """Final-ERP line continuity across four fixed seam bands (paper Sec. V-A, Fig. task-level).

    Fixed seam band of overlap p: columns c_p +- `band_half_px` (c_p the overlap centre column),
    rows between elevations +-`max_elevation_deg`;
    side zones: the `margin_px` columns left and right of it. LSD runs on the grey final ERP over
    band plus side zones; segments shorter than `min_length_px` or steeper than `max_angle_deg`
    from horizontal (nearly parallel to the seam) are dropped.

    Continuation: piece b continues piece a when both have the same polarity (bright side), b
    starts right of a's start, the horizontal gap
    from a's right end to b's left end is at most `max_gap_px` (overlapping pieces allowed),
    their directions differ by at most `angle_tol_deg`, and each facing endpoint lies within
    `offset_tol_px` (perpendicular) of the other piece's line. A *structure* is a connected
    chain of continuing pieces (curved ERP lines chain piecewise).

    Unit = one band of one frame. A chain is a *structure unit* when it overlaps the band and
    reaches at least `approach_px` past one of the band edges into a side zone (a line that
    enters the band from a side); it is *preserved* when it also reaches `beyond_px` past the
    other edge (it continues across the band, hence across any seam inside it). A seam that offsets
    a line by more than the tolerances cuts its chain: two structure units, none preserved.
    Chains wholly inside the band are not structures. Pooled continuity = sum(preserved) /
    sum(structures) over units; units with zero structures count in neither (excluded).
    """

    def __init__(self, grid, centre_columns: Sequence[float] | Mapping[int, float],
                 params: LineParams = LineParams()) -> None:
        self.params, self.width = params, grid.width
        if not isinstance(centre_columns, Mapping):
            centre_columns = dict(enumerate(centre_columns))
        self.centres = {int(k): float(v) for k, v in centre_columns.items()}
        w = grid.width
        self.half = int(round(scaled_px(params.band_half_px, w)))
        self.margin = int(round(scaled_px(params.margin_px, w)))
        self.rows = band_rows(grid, params.max_elevation_deg)
        self._lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)

    @classmethod
    def for_bank(cls, bank: ProjectionBank, params: LineParams = LineParams()) -> LineContinuity:
        return cls(bank.grid, {o.index: o.centre_column for o in bank.overlaps}, params)

    def _scaled(self, pixels: float) -> float:
        return scaled_px(pixels, self.width)

    def window(self, erp: np.ndarray, overlap: int) -> tuple[np.ndarray, int, int]:
        """Grey window of band plus side zones; band start and end columns in the window."""
        centre = rounded_column(self.centres[overlap])
        start = centre - self.half - self.margin
        cols = np.mod(np.arange(start, centre + self.half + self.margin + 1), self.width)
        grey = gray(erp)[self.rows[0]:self.rows[-1] + 1][:, cols]
        return np.ascontiguousarray(grey), self.margin, self.margin + 2 * self.half

    def segments(self, grey: np.ndarray) -> np.ndarray:
        """LSD segments (N, 5) as x1, y1, x2, y2, polarity with x1 <= x2, filtered by length and angle.

        Polarity (0 / 1) is the side of the segment the brighter region lies on (LSD orients each
        segment by its gradient): the two edges of a thin line have opposite polarity.
        """
        found = self._lsd.detect(grey)[0]
        if found is None:
            return np.zeros((0, 5))
        seg = found.reshape(-1, 4).astype(np.float64)
        swap = seg[:, 0] > seg[:, 2]
        seg[swap] = seg[swap][:, [2, 3, 0, 1]]
        seg = np.column_stack([seg, swap.astype(np.float64)])
        dx, dy = seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]
        length = np.hypot(dx, dy)
        angle = np.degrees(np.arctan2(np.abs(dy), dx))
        keep = (length >= self._scaled(self.params.min_length_px)) & (angle <= self.params.max_angle_deg)
        return seg[keep]

    def chains(self, segments: np.ndarray) -> np.ndarray:
        """Chain label of every segment (connected components of the continuation relation)."""
        n = len(segments)
        if n == 0:
            return np.zeros(0, np.int64)
        p = self.params
        x1, y1, x2, y2 = segments[:, :4].T
        polarity = segments[:, 4] if segments.shape[1] > 4 else np.zeros(n)
        dx, dy = x2 - x1, y2 - y1
        length = np.maximum(np.hypot(dx, dy), 1e-9)
        theta = np.arctan2(dy, dx)
        # a: rows, b: columns; b continues a
        gap = x1[None, :] - x2[:, None]
        overlap_allowed = np.minimum(dx[:, None], dx[None, :])
        dtheta = np.abs(theta[:, None] - theta[None, :]) % np.pi
        dtheta = np.degrees(np.minimum(dtheta, np.pi - dtheta))

        def distance(px, py, k):  # point (px, py) to the line of segment k, broadcast a x b
            return np.abs(dx[k] * (py - y1[k]) - dy[k] * (px - x1[k])) / length[k]
        a_idx, b_idx = np.arange(n)[:, None], np.arange(n)[None, :]
        offset = np.maximum(distance(x1[None, :], y1[None, :], a_idx), distance(x2[:, None], y2[:, None], b_idx))
        linked = ((x1[None, :] >= x1[:, None]) & (polarity[None, :] == polarity[:, None])
                  & (gap <= self._scaled(p.max_gap_px)) & (gap >= -overlap_allowed)
                  & (dtheta <= p.angle_tol_deg) & (offset <= self._scaled(p.offset_tol_px)))
        np.fill_diagonal(linked, False)
        labels = np.arange(n)

        def find(i):
            while labels[i] != i:
                labels[i] = labels[labels[i]]
                i = labels[i]
            return i
        for i, j in zip(*np.nonzero(linked)):
            ri, rj = find(i), find(j)
            if ri != rj:
                labels[max(ri, rj)] = min(ri, rj)
        return np.array([find(i) for i in range(n)])

    def count_window(self, segments: np.ndarray, band_start: float, band_end: float) -> tuple[int, int]:
        """(structures, preserved) of one band's segments (window columns)."""
        if not len(segments):
            return 0, 0
        labels = self.chains(segments)
        approach, beyond = self._scaled(self.params.approach_px), self._scaled(self.params.beyond_px)
        structures = preserved = 0
        for label in np.unique(labels):
            chain = segments[labels == label]
            lo, hi = chain[:, 0].min(), chain[:, 2].max()
            if hi < band_start or lo > band_end:
                continue  # does not touch the band
            left, right = band_start - lo, hi - band_end  # reach into the side zones
            if max(left, right) >= approach:
                structures += 1
                preserved += bool(min(left, right) >= beyond)
        return structures, preserved

    def units(self, erp: np.ndarray) -> list[UnitCount]:
        """One `UnitCount` per fixed seam band of a final ERP."""
        out = []
        for overlap in sorted(self.centres):
            grey, start, end = self.window(erp, overlap)
            structures, preserved = self.count_window(self.segments(grey), start, end)
            out.append(UnitCount(overlap, structures, preserved))
        return out

    def __call__(self, erp: np.ndarray) -> float:
        """Continuity of one ERP pooled over its bands (NaN if no band has a structure)."""
        return pooled_continuity(self.units(erp))


def pooled_continuity(units: Iterable[UnitCount]) -> float:
    """Sum of preserved / sum of structure units; zero-structure units count in neither (NaN if none)."""
    units = list(units)
    structures = sum(u.structures for u in units)
    return sum(u.preserved for u in units) / structures if structures else float('nan')


def per_output_continuity(frames: Iterable[Sequence[UnitCount]]) -> list[float]:
    """Per output (frame) continuity pooled over its bands; outputs with zero support omitted."""
    values = [pooled_continuity(units) for units in frames]
    return [v for v in values if math.isfinite(v)]
