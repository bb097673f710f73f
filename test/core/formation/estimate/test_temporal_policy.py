"""Scripted candidate sequences against each temporal acceptance rule."""
import pytest

from openpano_ros.core.formation.estimate.radius import RadiusCandidate
from openpano_ros.core.formation.estimate.temporal_policy import (
    POLICIES,
    RadiusHysteresis,
    RadiusStates,
    TemporalPolicy,
    classify_transitions,
    count_switches,
    immediate_policy,
    make_policy,
    replay,
    state_switches,
    suppression,
)


def cand(radius, improvement=0.3, source='features', overlap=0, current=30.0, source_group=None):
    return RadiusCandidate(overlap=overlap, radius=radius, scores={}, n_matches=20, source=source,
                           improvement=improvement, current=current, accelerate_px=0.5,
                           source_group=source_group)


# (selected radius, Delta S, source) per update; 'keep' repeats the accepted radius
SCRIPT = [
    (12.0, 0.30, 'features'),      # 0
    (12.0, 0.30, 'features'),      # 1
    (4.0, 0.80, 'features'),       # 2
    (12.0, 0.60, 'features'),      # 3
    (2.0, 0.20, 'photometric'),    # 4
    (2.0, 5.00, 'photometric'),    # 5  photometric never accelerates
    (4.0, 0.30, 'features'),       # 6
    (4.0, 0.90, 'features'),       # 7  second consecutive: confirmed even with a large gain
    ('keep', 0.0, 'features'),     # 8
    (1.0, 0.40, 'features'),       # 9
    (1.0, 0.0, 'none'),            # 10 no selection: clears the pending count
    (1.0, 0.40, 'features'),       # 11
    (2.0, 0.40, 'features'),       # 12 different radius restarts the count
    (2.0, 0.45, 'features'),       # 13
]

EXPECTED = {
    # (group, from, to, kind)
    'immediate': [(0, 30.0, 12.0, 'immediate'), (2, 12.0, 4.0, 'immediate'), (3, 4.0, 12.0, 'immediate'),
                  (5, 12.0, 2.0, 'confirmed'), (6, 2.0, 4.0, 'immediate'), (9, 4.0, 1.0, 'immediate'),
                  (12, 1.0, 2.0, 'immediate')],
    'two_confirmation': [(1, 30.0, 12.0, 'confirmed'), (5, 12.0, 2.0, 'confirmed'), (7, 2.0, 4.0, 'confirmed'),
                         (13, 4.0, 2.0, 'confirmed')],
    'ours': [(1, 30.0, 12.0, 'confirmed'), (2, 12.0, 4.0, 'accelerated'), (3, 4.0, 12.0, 'accelerated'),
             (5, 12.0, 2.0, 'confirmed'), (7, 2.0, 4.0, 'confirmed'), (13, 4.0, 2.0, 'confirmed')],
}


def run_script(policy):
    state = RadiusHysteresis(policy, initial_radius=30.0, overlap=2)
    for group, (radius, gain, source) in enumerate(SCRIPT):
        state.observe(cand(state.radius if radius == 'keep' else radius, gain, source), group=group)
    return state


@pytest.mark.parametrize('policy', sorted(EXPECTED))
def test_scripted_acceptance(policy):
    state = run_script(policy)
    got = [(e.group, e.from_radius, e.to_radius, e.kind) for e in state.events]
    assert got == EXPECTED[policy]
    assert all(e.overlap == 2 and e.source_group == e.group for e in state.events)


def test_summary_counts():
    summaries = {name: count_switches(run_script(name).events) for name in EXPECTED}
    assert summaries['immediate'].switches == 7 and summaries['immediate'].immediate == 6
    assert summaries['two_confirmation'].confirmed == 4 and summaries['two_confirmation'].accelerated == 0
    ours = summaries['ours']
    assert (ours.switches, ours.accelerated, ours.confirmed) == (6, 2, 4)
    assert ours.accelerated_fraction == pytest.approx(2 / 6)
    assert ours.per_overlap == {2: 6}
    # paper Table adaptive-state arithmetic
    assert suppression(15, 49) == pytest.approx(69.4, abs=0.05)
    assert suppression(6, 19) == pytest.approx(68.4, abs=0.05)


def test_photometric_needs_two_confirmations_for_every_policy():
    for name in POLICIES:
        state = RadiusHysteresis(name)
        assert state.observe(cand(2.0, 10.0, 'photometric')) is None
        event = state.observe(cand(2.0, 10.0, 'photometric'))
        assert event is not None and event.kind == 'confirmed' and event.source == 'photometric'
    fully_immediate = RadiusHysteresis(immediate_policy(photometric_confirmations=1))
    assert fully_immediate.observe(cand(2.0, 0.0, 'photometric')).kind == 'immediate'


def test_acceleration_threshold_is_inclusive_and_per_candidate():
    state = RadiusHysteresis('ours')
    assert state.observe(cand(4.0, 0.49)) is None
    state = RadiusHysteresis('ours')
    assert state.observe(cand(4.0, 0.5)).kind == 'accelerated'
    scaled = RadiusCandidate(overlap=0, radius=4.0, scores={}, n_matches=20, source='features',
                             improvement=0.3, accelerate_px=0.25)  # 0.5 px at 1280 on a 640 grid
    assert RadiusHysteresis('ours').observe(scaled).kind == 'accelerated'


def test_keep_current_clears_pending_and_group_tags():
    state = RadiusHysteresis('two_confirmation')
    state.observe(cand(12.0), group=5)
    assert state.pending == (12.0, 1)
    state.observe(cand(30.0), group=10)  # keep current
    assert state.pending is None
    state.observe(cand(12.0, source_group=14), group=15)
    event = state.observe(cand(12.0, source_group=19), group=20)
    assert (event.group, event.source_group) == (20, 19)


def test_unknown_policy_lists_known_names():
    with pytest.raises(ValueError, match='known: immediate, ours, two_confirmation'):
        make_policy('hysteresis')
    with pytest.raises(ValueError, match='unknown temporal policy'):
        RadiusHysteresis('fast')
    assert make_policy('ours') == TemporalPolicy('ours', 2, True, 2)


def test_replay_and_paper_classification():
    stream = []
    for group, (radius, gain, source) in enumerate(SCRIPT):
        if radius == 'keep':
            continue
        stream.append((group, {0: cand(radius, gain, source, overlap=0), 1: cand(30.0, 0.0, overlap=1)}))
    result = replay(stream, overlaps=[0, 1])
    states = {name: [30.0] + [h[0] for h in history] for name, (_, history) in result.items()}
    for name in states:  # frame-based and event-based switch counts agree
        assert state_switches(states[name]) == count_switches(result[name][0].events).switches
    assert result['ours'][0].radii == {0: 2.0, 1: 30.0}
    classes = classify_transitions(states['ours'], states['immediate'], states['two_confirmation'])
    assert classes['switches'] == 6
    # state-based (paper) classification: 12->4 at group 2 agrees with Immediate while
    # Two-confirmation is still at 12; the accelerated 4->12 at group 3 returns to the radius
    # Two-confirmation holds, so it counts as confirmed there (unlike the event kinds)
    assert (classes['accelerated'], classes['confirmed'], classes['other']) == (1, 5, 0)
    assert state_switches([30.0]) == 0


def test_radius_states_observe_all():
    states = RadiusStates('immediate', [0, 1, 2, 3])
    events = states.observe({0: cand(4.0, overlap=0), 1: cand(30.0, overlap=1)}, group=3, source_group=0)
    assert [(e.overlap, e.to_radius, e.source_group) for e in events] == [(0, 4.0, 0)]
    assert states.radii == {0: 4.0, 1: 30.0, 2: 30.0, 3: 30.0}
