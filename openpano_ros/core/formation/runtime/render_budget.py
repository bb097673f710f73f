"""Render budget: a render that degrades instead of dropping groups (ROS-free).

After a render (its job acceptance included) takes longer than `deadline_ms`, the next renders
drop optional work, one more step per render over the deadline, in this order:

1. `skip_wide_seam`: the adaptive seam search tries only the 72 px band, not the 120 px one;
2. `reuse_seams`: an overlap keeps its last seam path without a search (no cost image, no DP)
   while the colour difference along the path on the new images (core.formation.render.seams
   SeamTracker.path_difference: mean |RGB difference| / 255 at the path's pixels, winsorized) is at
   most `seam_reuse_difference` above its value when the path was found; otherwise the overlap is
   searched as usual;
3. `skip_margin_strips`: the fusion-margin strips a seam near its band edge needs are not warped
   again when they were warped within the last `stale_strip_renders` renders (the fusion reads
   that earlier warp of the same camera; a strip never warped, or older, is still warped, so no
   pixel the fusion reads is left black).

Step 2 is also taken on every render but each `seam_every`-th (a live setting, 1 offline): a seam
search is the render's largest optional cost, and a path that still fits its overlap needs none.
One step is undone after `recover_renders` consecutive renders under `recover_fraction` of the
deadline. A group is dropped (by the scheduler's drop-oldest queue) only when even the cheapest
render cannot keep up. `deadline_ms` 0 never degrades. Every step is counted.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

SKIP_WIDE_SEAM, REUSE_SEAMS, SKIP_MARGIN_STRIPS = 'skip_wide_seam', 'reuse_seams', 'skip_margin_strips'
STEPS = (SKIP_WIDE_SEAM, REUSE_SEAMS, SKIP_MARGIN_STRIPS)  # the degradation order


@dataclass(frozen=True)
class BudgetParams:
    """Off by default, so offline formations (evaluation, tests) do not depend on machine speed; the
    stitcher's settings turn it on (`deadline_ms` 45 in core.pipeline.settings, see budget_params)."""

    deadline_ms: float = 0.0
    seam_reuse_difference: float = 0.02  # allowed rise of a kept path's colour difference (/255)
    seam_every: int = 1  # seams searched on every seam_every-th render, kept where they still fit between
    recover_fraction: float = 0.7
    recover_renders: int = 20
    stale_strip_renders: int = 10

    def __post_init__(self) -> None:
        if self.deadline_ms < 0 or self.seam_reuse_difference < 0:
            raise ValueError('deadline_ms and seam_reuse_difference must be >= 0')
        if not 0 < self.recover_fraction <= 1 or min(self.recover_renders, self.stale_strip_renders,
                                                     self.seam_every) < 1:
            raise ValueError('recover_fraction must be in (0, 1], recover_renders, stale_strip_renders and '
                             'seam_every >= 1')


def budget_params(settings: Mapping[str, Any]) -> BudgetParams:
    """The budget of the stitcher settings (core.pipeline.settings: deadline_ms, seam_reuse_difference,
    seam_every)."""
    return BudgetParams(float(settings['deadline_ms']), float(settings['seam_reuse_difference']),
                        int(settings['seam_every']))


class RenderBudget:
    """Degradation level from the last render times; counters of what each level dropped."""

    def __init__(self, params: BudgetParams = BudgetParams()) -> None:
        self.params = params
        self.level = 0
        self.over_deadline = 0  # renders over the deadline
        self.renders_at: dict[str, int] = dict.fromkeys(STEPS, 0)  # renders that ran with each step on
        self.wide_tries_skipped = 0
        self.seams_reused = 0
        self.strips_skipped = 0
        self._calm = 0

    def steps(self, render: int = 0) -> tuple[str, ...]:
        """The steps render number `render` takes (seams kept between every `seam_every`-th)."""
        steps = STEPS[:self.level]
        if render % self.params.seam_every and REUSE_SEAMS not in steps:
            steps += (REUSE_SEAMS,)
        return steps

    def observe(self, seconds: float, steps: tuple[str, ...] = ()) -> None:
        """A render took `seconds` with `steps` on: count them, then raise or lower the level."""
        for step in steps:
            self.renders_at[step] += 1
        deadline = self.params.deadline_ms * 1e-3
        if deadline <= 0:
            return
        if seconds > deadline:
            self.over_deadline += 1
            self.level = min(self.level + 1, len(STEPS))
            self._calm = 0
        elif seconds < self.params.recover_fraction * deadline and self.level:
            self._calm += 1
            if self._calm >= self.params.recover_renders:
                self.level -= 1
                self._calm = 0
        else:
            self._calm = 0

    def counters(self) -> dict[str, int]:
        return {'degrade_level': self.level, 'over_deadline': self.over_deadline,
                **{f'renders_{step}': n for step, n in self.renders_at.items()},
                'wide_seam_tries_skipped': self.wide_tries_skipped, 'seams_reused': self.seams_reused,
                'margin_strips_skipped': self.strips_skipped}
