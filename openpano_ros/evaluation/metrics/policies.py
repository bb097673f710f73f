"""The temporal-policy ablation.

- `replay_policies` / `policy_ablation`: the same radius scores through the three temporal
  policies (Table adaptive-state): switches, accelerated / confirmed, suppression.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from openpano_ros.core.formation.estimate.temporal_policy import RadiusStates, SwitchSummary


def rebased_candidate(candidate, current: float, min_improvement: float, min_photometric_improvement: float):
    """The candidate a selector would have proposed from the same scores with `current` accepted.

    Scores S_p(r) of a frame do not depend on the accepted radius; only the proposal ("keep
    current" unless the best radius improves on `current` by the margin) and the improvement do.
    """
    if candidate.source == 'none' or not candidate.scores or candidate.best is None:
        return replace(candidate, radius=current, current=current, improvement=0.0)
    score = candidate.scores.get(current, math.nan)
    best = candidate.best
    if not math.isfinite(score):
        if candidate.source == 'photometric':
            return replace(candidate, radius=best, current=current, improvement=math.inf)
        return replace(candidate, radius=current, current=current, improvement=0.0)
    improvement = score - candidate.scores[best]
    margin = min_photometric_improvement if candidate.source == 'photometric' else min_improvement
    return replace(candidate, radius=best if improvement >= margin else current, current=current,
                   improvement=float(improvement))


def replay_policies(stream: Sequence[tuple[int, Mapping[int, object]]], overlaps: Sequence[int],
                    min_improvement: float, min_photometric_improvement: float,
                    policies: Sequence[str] = ('immediate', 'two_confirmation', 'ours'),
                    initial_radius: float = 30.0) -> dict[str, tuple[RadiusStates, np.ndarray]]:
    """Each policy on the same per-frame scores [(group, {overlap: candidate})], candidates rebased
    on that policy's own accepted radius. Returns per policy its `RadiusStates` and the accepted
    states after every retained frame, (T, P) in `overlaps` order."""
    from openpano_ros.core.formation.estimate.temporal_policy import RadiusStates

    out = {}
    for name in policies:
        states = RadiusStates(name, overlaps, initial_radius)
        history = []
        for group, candidates in stream:
            radii = states.radii
            rebased = {p: rebased_candidate(c, radii[p], min_improvement, min_photometric_improvement)
                       for p, c in candidates.items() if p in radii}
            states.observe(rebased, group)
            history.append([states.radii[p] for p in overlaps])
        out[name] = (states, np.array(history, dtype=np.float64).reshape(-1, len(overlaps)))
    return out


@dataclass(frozen=True)
class PolicyAblation:
    """Table adaptive-state counts: switches per policy, Ours' accelerated / confirmed events."""

    switches: dict[str, int]
    accelerated: int
    confirmed: int
    other: int
    opportunities: int
    events: dict[str, SwitchSummary] = field(default_factory=dict)  # per policy: the summary of its events

    @property
    def suppression(self) -> float:
        from openpano_ros.core.formation.estimate.temporal_policy import suppression
        return suppression(self.switches.get('ours', 0), self.switches.get('immediate', 0))

    @property
    def accelerated_fraction(self) -> float:
        total = self.accelerated + self.confirmed
        return self.accelerated / total if total else float('nan')


def policy_ablation(replayed: Mapping[str, tuple[RadiusStates, np.ndarray]]) -> PolicyAblation:
    """Switch counts (state changes between consecutive retained frames, pooled over overlaps,
    first frame none) and the paper's classification of Ours' transitions."""
    from openpano_ros.core.formation.estimate.temporal_policy import (
        classify_transitions,
        count_switches,
        state_switches,
    )

    # the state before the first retained frame is the initial radius: prepend it so that a switch
    # accepted at the first retained frame counts too
    hist = {name: np.vstack([np.full((1, h.shape[1]), 30.0), h]) if len(h) else h
            for name, (_, h) in replayed.items()}
    switches = {name: state_switches(h) for name, h in hist.items()}
    cls = {'accelerated': 0, 'confirmed': 0, 'other': 0}
    if all(k in hist for k in ('ours', 'immediate', 'two_confirmation')):
        cls = classify_transitions(hist['ours'], hist['immediate'], hist['two_confirmation'])
    first = next(iter(hist.values()), np.zeros((0, 0)))
    opportunities = max(first.shape[0] - 1, 0) * first.shape[1]  # retained frames x overlaps
    events = {name: count_switches(states.events) for name, (states, _) in replayed.items()}
    return PolicyAblation(switches, cls['accelerated'], cls['confirmed'], cls['other'], opportunities, events)
