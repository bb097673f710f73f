"""Formation presets on the synthetic rig, against its ground truth."""
from dataclasses import replace

import numpy as np
import pytest
from support.waiting import wait_until

from openpano_ros.core.formation.estimate.depth.numerics import DepthParams
from openpano_ros.core.formation.estimate.radius import RadiusParams
from openpano_ros.core.formation.methods import METHODS, make_formation, seam
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.render.seams import SeamTracker
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import RADIUS_BANK_M, ProjectionBank
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.scheduler import ScheduledStitcher
from openpano_ros.evaluation.experiments import evaluate_synthetic
from openpano_ros.sim import (
    FIELD_PHOTOMETRIC,
    NEAR_DISTANCES,
    OVERLAP_AZIMUTHS_DEG,
    Photometric,
    SceneConfig,
    SyntheticScene,
    load_or_render_sequence,
)

GRID = ErpGrid(640, 320)


def nearest_in_inverse_depth(distance: float) -> float:
    return min(RADIUS_BANK_M, key=lambda r: abs(1 / r - 1 / distance))


def overlap_distance(overlap, distances) -> float:
    azimuth = np.degrees(GRID.angles(overlap.centre_column, 0)[0])
    k = int(np.argmin([abs((azimuth - a + 180) % 360 - 180) for a in OVERLAP_AZIMUTHS_DEG]))
    return distances[k]


def test_near_obstacles_select_the_nearest_radius_in_inverse_depth(half_rig, half_bank):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 1)
    formation = make_formation('per_seam', half_bank)
    result = formation.radius_job(Group(groups[0].stamp_ns, groups[0].images, index=0))()
    for overlap in half_bank.overlaps:
        candidate = result.candidates[overlap.index]
        expected = nearest_in_inverse_depth(overlap_distance(overlap, NEAR_DISTANCES))
        assert candidate.source == 'features' and candidate.n_matches >= 8
        assert candidate.best == expected, (overlap, candidate.scores)


def test_too_few_features_fall_back_to_photometric(half_rig, half_bank):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 1)
    params = FormationParams(radius=RadiusParams(max_features=3))
    formation = make_formation('per_seam', half_bank, params)
    result = formation.radius_job(Group(groups[0].stamp_ns, groups[0].images, index=0))()
    assert {c.source for c in result.candidates.values()} == {'photometric'}
    # the fallback needs two confirmations: nothing is accepted after one estimate
    formation.accept(result, 1)
    assert set(formation.radii.values()) == {30.0}
    formation.accept(result, 2)
    front = next(o for o in half_bank.overlaps if abs(o.centre_column - GRID.width / 2) < 1)
    assert formation.radii[front.index] < 30.0  # the 1.5 m obstacle ahead pulls the radius in


def test_known_exposure_gains_are_recovered(half_rig, half_bank):
    true_gains = np.array([0.85, 1.15, 0.92, 1.1])
    photometric = Photometric(gains=tuple(true_gains))
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='far'), 1, photometric)
    formation = make_formation('fixed_feather', half_bank)
    result = formation.exposure.job(Group(groups[0].stamp_ns, groups[0].images, index=0))()
    formation.accept(result, 0)
    correction = formation.exposure.gains  # applied to camera i's layer
    relative = true_gains / np.exp(np.log(true_gains).mean())
    recovered = 1 / correction / np.exp(np.log(1 / correction).mean(axis=0))
    assert np.abs(recovered / relative[:, None] - 1).max() < 0.02


@pytest.mark.parametrize('method', ['fixed_feather', 'ours'])
def test_last_render_warped_times_gains_are_the_corrected_layers(half_rig, half_bank, method):
    """What the metrics read: the last render's warped layers, corrected with its record's gains."""
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='far'), 1, Photometric(gains=(0.85, 1.15, 0.92, 1.1)))
    formation = make_formation(method, half_bank)
    formation.accept(formation.exposure.job(Group(groups[0].stamp_ns, groups[0].images, index=0))(), 0)
    gains = formation.exposure.gains
    assert np.abs(gains - 1).max() > 0.05
    formation.render(groups[0].images)
    record = formation.last_render
    applied = np.ones_like(gains) if record.gains is None else record.gains
    overlap = half_bank.overlaps[0]
    column = int(round(overlap.centre_column))
    for camera in (overlap.left, overlap.right):
        valid = record.layers[camera].valid[:, column]
        raw = record.layers[camera].warp(groups[0].images[camera])[valid, column].astype(float)
        corrected = np.minimum(record.warped[camera][valid, column] * applied[camera], 255)
        assert np.abs(corrected - np.minimum(raw * gains[camera], 255)).max() <= 1.0


def test_ours_beats_fixed_radius_on_near_field_geometry(half_rig, half_bank):
    config = SceneConfig(kind='near')
    groups = load_or_render_sequence(half_rig, config, 5)
    results = evaluate_synthetic(half_bank, SyntheticScene(config), groups, ['fixed_radius', 'ours'])
    (fixed_med, fixed_p90), (ours_med, ours_p90) = results['fixed_radius'].summary, results['ours'].summary
    assert ours_med <= 0.6 * fixed_med and ours_p90 <= 0.6 * fixed_p90
    (fixed_med, fixed_p90), (ours_med, ours_p90) = results['fixed_radius'].akaze_summary, results['ours'].akaze_summary
    assert ours_med <= 0.6 * fixed_med and ours_p90 <= 0.6 * fixed_p90


@pytest.mark.parametrize('name', sorted(METHODS))
def test_every_method_renders_a_covered_erp_close_to_the_truth(half_rig, half_bank, name):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='far'), 2, grid=GRID)
    stitcher = ScheduledStitcher(make_formation(name, half_bank))
    try:
        outputs = [stitcher.process(Group(g.stamp_ns, g.images)) for g in groups]
    finally:
        stitcher.close()
    erp, truth = outputs[-1].erp, groups[-1].erp
    assert erp.shape == truth.shape and erp.dtype == np.uint8
    # far field: the 30 m layers already fit; the fused ERP must be close to the true panorama
    rows = slice(GRID.height // 6, GRID.height * 5 // 6)
    error = np.abs(erp[rows].astype(float) - truth[rows]).mean()
    assert error < 6.0, error


def test_unknown_method_is_a_clear_error(half_bank):
    with pytest.raises(ValueError, match="unknown method 'best' \\(known: fixed_feather, fixed_radius"):
        make_formation('best', half_bank)
    with pytest.raises(ValueError, match='render_threads must be >= 1, got 0'):
        FormationParams(render_threads=0)
    with pytest.raises(ValueError, match='unknown temporal policy'):
        make_formation('ours', half_bank, replace(FormationParams(), temporal_policy='sometimes'))


def test_render_threads_do_not_change_the_erp(half_rig, half_bank):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 3)
    erps = {}
    for threads in (1, 2):
        formation = make_formation('ours', half_bank, FormationParams(render_threads=threads))
        job = formation.radius_job(Group(groups[0].stamp_ns, groups[0].images, index=0))
        formation.accept(job(), 0)
        formation.accept(job(), 1)
        erps[threads] = [formation.render(g.images).copy() for g in groups]
    assert any(r != 30.0 for r in formation.radii.values())  # layers other than the base ones
    assert all(np.array_equal(a, b) for a, b in zip(erps[1], erps[2]))


def test_formations_scale_seam_and_fusion_lengths_to_their_erp(half_bank):
    formation = make_formation('ours', half_bank)  # a 640-wide bank: half the paper's pixel lengths
    assert half_bank.grid.width == 640
    assert {t.band_half_width(True) for t in formation.trackers.values()} == {60}
    assert formation.fusion.params.sigma == 4.0 and formation.params.fusion.sigma == 8.0


def test_seams_of_a_2560_wide_erp_are_searched_on_every_second_pixel(half_rig, monkeypatch):
    """At 2560x1280 the seams are searched on a 1280-wide grid: full-resolution paths within the
    warped bands (no black pixel where the search on every pixel has none, with the paths held at the
    band edges), the ERP the same outside the seam bands, and the paths' colour difference on the full
    layers within 15 % of that search's."""
    bank = ProjectionBank(half_rig, ErpGrid(2560, 1280), (4.0, 30.0))
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 2, FIELD_PHOTOMETRIC)
    first = Group(groups[0].stamp_ns, groups[0].images, index=0)
    rendered = {}
    for search_width in (1280, 4096):  # the shipped grid, and one wider than the ERP (a full search)
        monkeypatch.setattr(seam, 'SEAM_SEARCH_WIDTH', search_width)
        formation = make_formation('ours', bank)
        for job in formation.jobs(first, ('exposure', 'radius')).values():
            formation.accept(job(), 0)
        for p, tracker in formation.trackers.items():  # previous paths at the band edges, where they stay
            edge = tracker.band_half_width(True) * (1 if p % 2 else -1)
            rows = 1280 // formation.seam_step
            tracker._previous = np.full(rows, round(tracker.centre_column) + edge) % tracker.width
        erp = [formation.render(g.images) for g in groups][-1]
        record = formation.last_render
        difference = [SeamTracker(0.0, 2560).path_difference(
            record.warped[o.left], record.warped[o.right], record.layers[o.left].valid, record.layers[o.right].valid,
            record.seams[o.index].columns) for o in bank.overlaps]
        rendered[search_width] = erp, formation, np.array(difference)
    (coarse, formation, coarse_difference), (fine, full, fine_difference) = rendered[1280], rendered[4096]
    assert formation.seam_step == 2 and full.seam_step == 1
    assert all(p.columns.shape == (1280,) for p in formation.last_render.seams.values())
    def dark(erp: np.ndarray) -> np.ndarray:
        return erp.astype(np.int32).sum(axis=2) < 15
    assert not (dark(coarse) & ~dark(fine)).any()
    reach = full._band + full.fusion.read_margin
    bands = np.zeros(2560, bool)
    for overlap in bank.overlaps:
        bands[np.arange(round(overlap.centre_column) - reach, round(overlap.centre_column) + reach + 1) % 2560] = True
    assert np.array_equal(coarse[:, ~bands], fine[:, ~bands])
    assert np.all(coarse_difference <= 1.15 * fine_difference), (coarse_difference, fine_difference)


@pytest.mark.parametrize('method', ['ours', 'depth'])
def test_background_builds_install_the_inline_layers_at_a_later_render(half_rig, half_bank, method):
    """Off the render thread the accepted layers and warp plans are the same; the render that starts
    after the build has finished installs them, and their CPU time is kept as job.build."""
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 2)
    inline = make_formation(method, half_bank, FormationParams(depth=DepthParams(depth_every=1)))
    background = make_formation(method, half_bank, FormationParams(depth=DepthParams(depth_every=1),
                                                              background_builds=True))
    result = inline.radius_job(Group(groups[0].stamp_ns, groups[0].images, index=0))()
    base = list(background.layers)
    for formation in (inline, background):
        formation.accept(result, 1)
        formation.accept(result, 2)  # a second confirmation while the first build may still run
    assert any(r != 30.0 for r in inline.radii.values()) and background.radii == inline.radii
    assert background.layers == base and background.builds.busy  # accepted; not yet installed
    wait_until(lambda: background.builds.ready)
    background.render(groups[1].images)
    wait_until(lambda: background.builds.ready or not background.builds.busy)
    background.render(groups[1].images)  # anything accepted meanwhile is installed now
    assert not background.builds.busy
    for built, composed in zip(background.layers, inline.layers):
        assert all(np.array_equal(getattr(built, k), getattr(composed, k)) for k in ('map1', 'map2', 'valid', 'weight'))
    assert [len(w.rects) for w in background._warps] == [len(w.rects) for w in inline._warps]
    assert background._margin_warps.keys() == inline._margin_warps.keys()
    assert 'job.build' in background.stage_times.summary()
