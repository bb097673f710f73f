"""Temporal acceptance of radius candidates (paper Sec. IV-A, Sec. IV-E and Sec. V "Temporal-policy
ablation", Table adaptive-state).

A candidate (`radius_selection.RadiusCandidate`) proposes a radius for one overlap; a proposal
equal to the accepted radius ("keep current") is no selection. Policies:

- `immediate`: a feature-supported selection is accepted at once (kind 'immediate').
- `two_confirmation`: accepted after two consecutive identical selections (kind 'confirmed').
- `ours`: accepted after one update when Delta S_p = S_p(r_current) - S_p(r_hat) >=
  `candidate.accelerate_px` (0.5 px at 1280 columns; kind 'accelerated'), otherwise after two
  consecutive identical selections (kind 'confirmed'). When a selection is the second
  consecutive one it counts as 'confirmed' even if it would also pass the acceleration test,
  matching the paper's definition (a transition that agrees with Two-confirmation is confirmed).

The photometric fallback always needs two consecutive confirmations, for every policy including
`immediate` (default `photometric_confirmations=2`; "the photometric fallback always needs two",
so the ablation varies only the feature rule). `immediate_policy(photometric_confirmations=1)`
gives a fully immediate variant.

Consecutive means consecutive observations: a selection of another radius restarts the count
with that radius, and a "keep current" or a 'none' candidate clears it. Selections from
different sources count together (feature then photometric selection of the same radius is two).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from openpano_ros.core.formation.estimate.radius import RadiusCandidate

AcceptKind = Literal['accelerated', 'confirmed', 'immediate']


@dataclass(frozen=True)
class TemporalPolicy:
    """How many consecutive identical selections a switch needs, per candidate source."""

    name: str
    feature_confirmations: int = 2
    accelerate: bool = False
    photometric_confirmations: int = 2

    def __post_init__(self) -> None:
        if self.feature_confirmations < 1 or self.photometric_confirmations < 1:
            raise ValueError(f'{self.name}: confirmations must be >= 1')


def immediate_policy(photometric_confirmations: int = 2) -> TemporalPolicy:
    return TemporalPolicy('immediate', 1, False, photometric_confirmations)


def two_confirmation_policy() -> TemporalPolicy:
    return TemporalPolicy('two_confirmation', 2, False, 2)


def ours_policy() -> TemporalPolicy:
    return TemporalPolicy('ours', 2, True, 2)


POLICIES = {
    'immediate': immediate_policy,
    'two_confirmation': two_confirmation_policy,
    'ours': ours_policy,
}


def make_policy(policy: str | TemporalPolicy) -> TemporalPolicy:
    """A policy by name (`POLICIES`); ValueError listing the known names for an unknown one."""
    if isinstance(policy, TemporalPolicy):
        return policy
    try:
        return POLICIES[policy]()
    except KeyError:
        raise ValueError(f'unknown temporal policy {policy!r} (known: {", ".join(sorted(POLICIES))})') from None


@dataclass(frozen=True)
class AcceptEvent:
    """One accepted radius switch of one overlap."""

    group: int  # processed-group index at which the switch was accepted
    source_group: int  # group whose images produced the accepted candidate
    overlap: int
    from_radius: float
    to_radius: float
    kind: AcceptKind
    source: str = 'features'
    improvement: float = 0.0


class RadiusHysteresis:
    """Per-overlap state machine: accepted radius plus the pending (radius, count) selection."""

    def __init__(self, policy: str | TemporalPolicy = 'ours', initial_radius: float = 30.0,
                 overlap: int | None = None) -> None:
        self.policy = make_policy(policy)
        self.radius = float(initial_radius)
        self.overlap = overlap
        self.pending: tuple[float, int] | None = None
        self.events: list[AcceptEvent] = []
        self._observations = 0

    def reset(self, radius: float = 30.0) -> None:
        self.radius, self.pending = float(radius), None

    def observe(self, candidate: RadiusCandidate, group: int | None = None,
                source_group: int | None = None) -> AcceptEvent | None:
        """Feed one candidate; returns the accepted switch, if any (also appended to `events`).

        `group` defaults to a running count of observations; `source_group` to the candidate's
        `source_group`, else `group`.
        """
        if group is None:
            group = self._observations
        self._observations += 1
        if source_group is None:
            source_group = candidate.source_group
        if source_group is None:
            source_group = group
        source = candidate.source
        selected = None if candidate.radius is None else float(candidate.radius)
        if source == 'none' or selected is None or selected == self.radius:
            self.pending = None
            return None
        count = self.pending[1] + 1 if self.pending and self.pending[0] == selected else 1
        needed = (self.policy.photometric_confirmations if source == 'photometric'
                  else self.policy.feature_confirmations)
        kind: AcceptKind | None = None
        if count >= needed:
            kind = 'immediate' if needed == 1 else 'confirmed'
        elif (self.policy.accelerate and source == 'features'
              and candidate.improvement >= candidate.accelerate_px):
            kind = 'accelerated'
        if kind is None:
            self.pending = (selected, count)
            return None
        overlap = self.overlap if self.overlap is not None else candidate.overlap
        event = AcceptEvent(int(group), int(source_group), int(overlap), self.radius, selected, kind,
                            source, float(candidate.improvement))
        self.radius, self.pending = selected, None
        self.events.append(event)
        return event


class RadiusStates:
    """Hysteresis of every overlap under one policy; `radii` are the accepted states."""

    def __init__(self, policy: str | TemporalPolicy, overlaps: Iterable[int], initial_radius: float = 30.0) -> None:
        self.policy = make_policy(policy)
        self.machines = {int(p): RadiusHysteresis(self.policy, initial_radius, int(p)) for p in overlaps}

    @property
    def radii(self) -> dict[int, float]:
        return {p: m.radius for p, m in self.machines.items()}

    @property
    def events(self) -> list[AcceptEvent]:
        return sorted((e for m in self.machines.values() for e in m.events), key=lambda e: (e.group, e.overlap))

    def observe(self, candidates: Mapping[int, RadiusCandidate], group: int | None = None,
                source_group: int | None = None) -> list[AcceptEvent]:
        accepted = []
        for p, candidate in candidates.items():
            event = self.machines[int(p)].observe(candidate, group, source_group)
            if event is not None:
                accepted.append(event)
        return accepted


def replay(stream: Iterable[tuple[int, Mapping[int, RadiusCandidate]]], overlaps: Iterable[int],
           policies: Iterable[str] = ('immediate', 'two_confirmation', 'ours'),
           initial_radius: float = 30.0) -> dict[str, tuple[RadiusStates, list[dict[int, float]]]]:
    """Run the same candidate stream [(group, {overlap: candidate})] through several policies.

    Returns per policy the final `RadiusStates` and the accepted radii after each update.
    """
    overlaps = list(overlaps)
    states = {name: RadiusStates(name, overlaps, initial_radius) for name in policies}
    history: dict[str, list[dict[int, float]]] = {name: [] for name in states}
    for group, candidates in stream:
        for name, st in states.items():
            st.observe(candidates, group)
            history[name].append(st.radii)
    return {name: (states[name], history[name]) for name in states}


@dataclass(frozen=True)
class SwitchSummary:
    switches: int
    accelerated: int
    confirmed: int
    immediate: int
    per_overlap: dict[int, int] = field(default_factory=dict)

    @property
    def accelerated_fraction(self) -> float:
        """Accelerated / (accelerated + confirmed) (Table adaptive-state "Acc. (%)"), NaN if none."""
        total = self.accelerated + self.confirmed
        return self.accelerated / total if total else float('nan')


def count_switches(events: Iterable[AcceptEvent]) -> SwitchSummary:
    """Switch count and accepted kinds of a list of events (pooled over overlaps)."""
    events = list(events)
    kinds = [e.kind for e in events]
    per_overlap: dict[int, int] = {}
    for e in events:
        per_overlap[e.overlap] = per_overlap.get(e.overlap, 0) + 1
    return SwitchSummary(len(events), kinds.count('accelerated'), kinds.count('confirmed'),
                         kinds.count('immediate'), per_overlap)


def suppression(switches: int, immediate_switches: int) -> float:
    """Reduction of switches relative to Immediate, in percent (Table adaptive-state "Supp.")."""
    return 100.0 * (1.0 - switches / immediate_switches) if immediate_switches else float('nan')


def state_switches(states: Sequence[float] | np.ndarray) -> int:
    """Switches of accepted-radius states over retained frames (T,) or (T, P); first frame none."""
    s = np.asarray(states, dtype=np.float64)
    if len(s) < 2:
        return 0
    return int(np.count_nonzero(s[1:] != s[:-1]))


def classify_transitions(ours: Sequence | np.ndarray, immediate: Sequence | np.ndarray,
                         two_confirmation: Sequence | np.ndarray) -> dict[str, int]:
    """Paper classification of Ours transitions on per-frame accepted states (T,) or (T, P).

    At a frame where Ours switches, the transition is 'accelerated' when Ours agrees with
    Immediate while Two-confirmation still differs, 'confirmed' when it agrees with
    Two-confirmation, and 'other' otherwise. Returns counts including 'switches'.
    """
    o, i, t = (np.asarray(x, dtype=np.float64) for x in (ours, immediate, two_confirmation))
    if not o.shape == i.shape == t.shape:
        raise ValueError(f'state sequences differ in shape: {o.shape}, {i.shape}, {t.shape}')
    if len(o) < 2:
        return {'switches': 0, 'accelerated': 0, 'confirmed': 0, 'other': 0}
    switched = o[1:] != o[:-1]
    acc = switched & (o[1:] == i[1:]) & (t[1:] != o[1:])
    conf = switched & (o[1:] == t[1:])
    return {'switches': int(switched.sum()), 'accelerated': int(acc.sum()), 'confirmed': int(conf.sum()),
            'other': int((switched & ~acc & ~conf).sum())}
