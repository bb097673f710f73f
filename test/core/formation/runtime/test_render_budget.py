"""Render budget: over the deadline the render drops its optional work in the documented order,
counts every step, and its ERP stays close to the full render (no black seams)."""
import numpy as np
import pytest

from openpano_ros.core.formation.methods import make_formation
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.runtime.render_budget import (
    REUSE_SEAMS,
    SKIP_MARGIN_STRIPS,
    SKIP_WIDE_SEAM,
    STEPS,
    BudgetParams,
    RenderBudget,
    budget_params,
)
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.settings import resolve
from openpano_ros.sim import FIELD_PHOTOMETRIC, SceneConfig, load_or_render_sequence


def test_levels_rise_per_render_over_the_deadline_and_fall_after_calm_renders():
    budget = RenderBudget(BudgetParams(deadline_ms=10.0, recover_fraction=0.5, recover_renders=3))
    assert budget.steps() == ()
    for level in (1, 2, 3, 3):
        budget.observe(0.011, budget.steps())
        assert budget.level == level
    assert budget.steps() == STEPS == (SKIP_WIDE_SEAM, REUSE_SEAMS, SKIP_MARGIN_STRIPS)
    assert budget.over_deadline == 4 and budget.renders_at == {SKIP_WIDE_SEAM: 3, REUSE_SEAMS: 2,
                                                               SKIP_MARGIN_STRIPS: 1}
    budget.observe(0.004)
    budget.observe(0.004)
    budget.observe(0.008)  # between recover_fraction and the deadline: the calm count restarts
    budget.observe(0.004)
    budget.observe(0.004)
    assert budget.level == 3
    budget.observe(0.004)
    assert budget.level == 2
    off = RenderBudget(BudgetParams(deadline_ms=0.0))
    off.observe(10.0)
    assert off.level == 0 and off.over_deadline == 0


def test_settings_give_the_budget():
    params = budget_params(resolve({'deadline_ms': 30.0}))
    assert params == BudgetParams(deadline_ms=30.0, seam_reuse_difference=0.02, seam_every=4)
    assert budget_params(resolve()).deadline_ms == 45.0
    with pytest.raises(ValueError, match='deadline_ms'):
        resolve({'deadline_ms': -1.0})


def test_seams_are_searched_on_every_nth_render_and_kept_between_where_they_fit(half_rig, half_bank):
    """seam_every 3 on a moving sequence (no deadline): renders 0, 3, 6 search every overlap, the
    others keep the paths that still fit; the ERP stays near the one of a search on every render."""
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 7, FIELD_PHOTOMETRIC)
    every_third = make_formation('ours', half_bank, FormationParams(budget=BudgetParams(seam_every=3)))
    every = make_formation('ours', half_bank)
    for formation in (every_third, every):
        first = Group(groups[0].stamp_ns, groups[0].images, index=0)
        for job in formation.jobs(first, ('exposure', 'radius')).values():
            formation.accept(job(), 0)
    reused = []
    for k, group in enumerate(groups):
        before = every_third.budget.seams_reused
        erp, reference = every_third.render(group.images), every.render(group.images)
        reused.append(every_third.budget.seams_reused - before)
        difference = np.abs(erp.astype(np.int16) - reference).max(axis=2)
        assert not difference[:, ~_seam_bands(every_third, half_bank)].any(), k  # the same ERP outside the bands
        assert difference.mean() < 0.5, k
    overlaps = len(half_bank.overlaps)
    assert [reused[k] for k in (0, 3, 6)] == [0, 0, 0] and every.budget.seams_reused == 0
    assert sum(reused) >= overlaps * 4 - 2  # kept on 4 renders, where the scene's motion lets them
    assert every_third.budget.steps(1) == (REUSE_SEAMS,) and every_third.budget.steps(3) == ()


def _dark(erp: np.ndarray) -> np.ndarray:
    return erp.astype(np.int32).sum(axis=2) < 15


def _seam_bands(formation, bank) -> np.ndarray:
    """(W,) columns within a seam band plus the fusion's read margin of an overlap centre."""
    width = bank.grid.width
    reach = formation._band + formation.fusion.read_margin
    columns = np.zeros(width, bool)
    for overlap in bank.overlaps:
        columns[np.arange(round(overlap.centre_column) - reach, round(overlap.centre_column) + reach + 1) % width] = 1
    return columns


def _held_near_band_edges(formation, bank):
    """Previous seam paths 10 px inside the band edges: the fusion then reads the margin strips."""
    for p, tracker in formation.trackers.items():
        edge = formation._band - 10 if p % 2 else 10 - formation._band
        tracker._previous = np.full(bank.grid.height, round(tracker.centre_column) + edge) % bank.grid.width


def test_a_tiny_deadline_takes_the_steps_in_order_and_the_erp_stays_valid(half_rig, half_bank):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 2, FIELD_PHOTOMETRIC)
    degraded = make_formation('ours', half_bank, FormationParams(budget=BudgetParams(deadline_ms=1e-3)))
    full = make_formation('ours', half_bank)
    first = Group(groups[0].stamp_ns, groups[0].images, index=0)
    for formation in (degraded, full):
        for job in formation.jobs(first, ('exposure', 'radius')).values():
            formation.accept(job(), 0)
        _held_near_band_edges(formation, half_bank)
    seen = []
    for k in range(6):
        images = groups[min(k, 1)].images  # group 0 twice, then group 1: a path may be reused or not
        steps = degraded.budget.steps()
        erp, reference = degraded.render(images), full.render(images)
        seen.append((steps, dict(degraded.budget.renders_at)))
        difference = np.abs(erp.astype(np.int16) - reference).max(axis=2)
        bands = _seam_bands(degraded, half_bank)
        assert not difference[:, ~bands].any(), (k, steps)  # outside the seam bands: the same ERP
        assert difference[:, bands].mean() < 6.0, (k, steps)  # other seam paths through the same layers
        assert not (_dark(erp) & ~_dark(reference)).any(), (k, steps)  # no black seams or strips
        if k == 0:
            assert np.array_equal(erp, reference)  # nothing dropped before a render ran over
    assert [s for s, _ in seen] == [(), STEPS[:1], STEPS[:2], STEPS, STEPS, STEPS]
    assert seen[-1][1] == {SKIP_WIDE_SEAM: 5, REUSE_SEAMS: 4, SKIP_MARGIN_STRIPS: 3}
    budget = degraded.budget
    assert budget.over_deadline == 6 and budget.level == 3
    assert budget.wide_tries_skipped == 5 * len(half_bank.overlaps)
    assert budget.seams_reused >= len(half_bank.overlaps)  # group 0 again: every path still fits
    assert all(path.half_width == degraded.trackers[p].band_half_width(adaptive=False)
               for p, path in degraded.last_render.seams.items())
    assert budget.counters()['margin_strips_skipped'] == budget.strips_skipped


def test_skipped_margin_strips_read_their_last_warp(half_rig, half_bank):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 2, FIELD_PHOTOMETRIC)
    formation = make_formation('ours', half_bank, FormationParams(budget=BudgetParams(deadline_ms=1e3)))
    reference = make_formation('ours', half_bank)
    for f in (formation, reference):
        _held_near_band_edges(f, half_bank)
        f.render(groups[0].images)  # the seams stay near the band edges: margin strips warped
    assert formation._strip_warped and formation.budget.strips_skipped == 0
    formation.budget.level = len(STEPS)  # the edge paths still fit group 1: reused, their strips needed again
    erp, full = formation.render(groups[1].images), reference.render(groups[1].images)
    assert formation.budget.seams_reused == len(half_bank.overlaps)
    assert formation.budget.strips_skipped == len(formation._strip_warped)
    difference = np.abs(erp.astype(np.int16) - full).max(axis=2)
    assert not difference[:, ~_seam_bands(formation, half_bank)].any()
    assert not (_dark(erp) & ~_dark(full)).any()


def test_strips_never_warped_are_warped_even_at_the_cheapest_level(half_rig, half_bank):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 1, FIELD_PHOTOMETRIC)
    formation = make_formation('ours', half_bank, FormationParams(budget=BudgetParams(deadline_ms=1e-3)))
    formation.budget.level = len(STEPS)
    _held_near_band_edges(formation, half_bank)
    erp = formation.render(groups[0].images)
    assert formation.budget.strips_skipped == 0 and formation._strip_warped
    reference = make_formation('per_seam', half_bank)
    _held_near_band_edges(reference, half_bank)
    assert not (_dark(erp) & ~_dark(reference.render(groups[0].images))).any()


def test_gain_table_equals_the_multiply_bit_for_bit():
    import cv2

    from openpano_ros.core.formation.render.seams import apply_gain
    image = np.random.default_rng(3).integers(0, 256, (40, 50, 3), dtype=np.uint8)
    for gain in ((0.84, 1.0, 1.18), 1.2, (0.5, 2.0, 0.999)):
        scale = tuple(np.broadcast_to(np.asarray(gain, float), (3,))) + (0.0,)
        assert np.array_equal(apply_gain(image, gain), cv2.multiply(image, scale))
    inplace = image.copy()
    apply_gain(inplace, (0.9, 1.1, 1.0), dst=inplace)
    assert np.array_equal(inplace, cv2.multiply(image, (0.9, 1.1, 1.0, 0.0)))
