"""Depth-aligned overlap bands (core.formation.estimate.depth) against the synthetic scenes' true depth."""
import pickle
from dataclasses import replace

import cv2
import numpy as np
import pytest

from openpano_ros import sim as syn
from openpano_ros.core.formation.estimate.depth import jobs as depth_jobs
from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import GreyViews
from openpano_ros.core.formation.estimate.depth.jobs import DepthJob
from openpano_ros.core.formation.estimate.depth.numerics import (
    ACCEPTED,
    FALLBACK,
    MEASURED,
    DepthParams,
    OverlapDepth,
    PhotometricCost,
    depth_search,
    dis_flow,
    epipolar_texture,
    propagate,
    sweep_refine,
)
from openpano_ros.core.formation.estimate.depth.results import DepthResult
from openpano_ros.core.formation.methods import make_formation
from openpano_ros.core.formation.methods.depth import DepthFormation, depth_range
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.core.pipeline.assembly import assemble
from openpano_ros.core.pipeline.scheduler import Group, ScheduledStitcher
from openpano_ros.evaluation.metrics import band_rows
from openpano_ros.evaluation.references import true_inverse_depth, true_measurements
from openpano_ros.paths import SOURCE_ROOT
from openpano_ros.sim import scenes

GRID = ErpGrid(640, 320)  # the grid of half_bank (test/conftest.py)
NEAR_M = 12.0  # true depths up to the bank's 12 m layer are scored relative to their inverse depth
FAR_ERROR = 0.03  # 1/m beyond: ~0.6 px of ERP misalignment at 640 columns for a 0.2 m baseline
NO_PROPAGATION = DepthParams(propagate_px=(), propagate_vertical_px=())


def first_group(rig, kind, photometric=syn.FIELD_PHOTOMETRIC):
    return syn.load_or_render_sequence(rig, scenes.scene_config(kind), 1, photometric, grid=GRID)[0]


@pytest.fixture(scope='module')
def estimator(half_bank):
    return DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank))


def seen_by_both(scene, pose, rig, overlap, rays, depth):
    """Band pixels whose true scene point both cameras of the overlap see (not occluded for either)."""
    points = rays * np.where(np.isfinite(depth), depth, 1e3)[..., None]
    seen = np.ones(depth.shape, bool)
    for camera in (rig.cameras[overlap.left], rig.cameras[overlap.right]):
        towards = points - camera.center_body
        distance = np.linalg.norm(towards, axis=-1)
        directions = (towards / distance[..., None]).reshape(-1, 3) @ pose.R_world_body.T
        _, hit = scene.trace(pose.R_world_body @ camera.center_body + pose.p_world_body, directions, pose)
        seen &= hit.reshape(depth.shape) >= np.minimum(distance, 500.0) * 0.99
    return seen


@pytest.mark.parametrize('kind', ['near', 'indoor', 'low_flight'])
def test_band_depth_matches_the_true_depth_on_textured_pixels(half_rig, half_bank, estimator, kind):
    group = first_group(half_rig, kind)
    scene = syn.SyntheticScene(scenes.scene_config(kind))
    rows = band_rows(half_bank.grid, 60.0)
    for overlap in half_bank.overlaps:
        depth = estimator.upsampled(overlap, estimator.measure(group.images, overlap, 4.0))
        band = estimator.output_band(overlap)
        true_depth = group.depth[:, band.columns]
        truth = 1.0 / np.clip(true_depth, 1.0, 30.0)
        both = seen_by_both(scene, group.pose, half_rig, overlap, band.rays, true_depth)
        textured = ((depth.confidence >= 0.5) & both)[rows]
        near = (true_depth <= NEAR_M)[rows]
        error = np.abs(depth.inverse_depth - truth)[rows]
        relative = error[textured & near] / truth[rows][textured & near]
        assert textured.mean() > 0.05 and relative.size > 300, (kind, overlap.index)
        assert np.median(relative) <= 0.05, (kind, overlap.index, np.median(relative))
        assert np.mean(relative < 0.10) > 0.6, (kind, overlap.index)  # outlines survive the filtering
        far = error[textured & ~near]
        if far.size > 500:  # beyond 12 m 5 % of the inverse depth is << 0.1 px of parallax: absolute there
            assert np.median(far) <= FAR_ERROR, (kind, overlap.index, np.median(far))


def relative_errors(rig, bank, estimator, group, scene, confident_only=True):
    """Relative inverse-depth errors of `measure` on the near band pixels both cameras see (and,
    with `confident_only`, that it is confident on)."""
    rows, pooled = band_rows(bank.grid, 60.0), []
    for overlap in bank.overlaps:
        depth = estimator.upsampled(overlap, estimator.measure(group.images, overlap, 4.0))
        band = estimator.output_band(overlap)
        true_depth = group.depth[:, band.columns]
        truth = 1.0 / np.clip(true_depth, 1.0, 30.0)
        kept = (true_depth <= NEAR_M) & seen_by_both(scene, group.pose, rig, overlap, band.rays, true_depth)
        if confident_only:
            kept &= depth.confidence >= 0.5
        pooled.append((np.abs(depth.inverse_depth - truth) / truth)[rows][kept[rows]])
    return np.concatenate(pooled)


@pytest.mark.parametrize('kind', ['indoor', 'low_flight'])
def test_photometric_refinement_brings_the_band_depth_closer_to_the_truth(half_rig, half_bank, estimator, kind):
    group = first_group(half_rig, kind)  # field photometry: gains, vignetting and noise differ between cameras
    scene = syn.SyntheticScene(scenes.scene_config(kind))
    unrefined = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank),
                               DepthParams(refine_steps=0))
    before = relative_errors(half_rig, half_bank, unrefined, group, scene)
    after = relative_errors(half_rig, half_bank, estimator, group, scene)
    assert np.percentile(after, 90) <= 0.85 * np.percentile(before, 90)
    assert np.median(after) <= np.median(before)


def near_errors(rig, bank, estimator, group, scene, depths):
    """Relative inverse-depth errors of per-overlap flow-grid maps `depths` on the near band pixels
    both cameras see."""
    rows, pooled = band_rows(bank.grid, 60.0), []
    for overlap in bank.overlaps:
        depth = estimator.upsampled(overlap, depths[overlap.index])
        band = estimator.output_band(overlap)
        true_depth = group.depth[:, band.columns]
        truth = 1.0 / np.clip(true_depth, 1.0, 30.0)
        kept = (true_depth <= NEAR_M) & seen_by_both(scene, group.pose, rig, overlap, band.rays, true_depth)
        pooled.append((np.abs(depth.inverse_depth - truth) / truth)[rows][kept[rows]])
    return np.concatenate(pooled)


@pytest.mark.parametrize('kind', ['near', 'indoor'])
def test_refining_the_previous_map_is_as_accurate_as_measuring_afresh(half_rig, half_bank, estimator, kind):
    """`refined_from` the map of the group before (no DIS flow, no triangulated fields) against
    `measure` on the same group, both refined (relative error P90 measured: near 4.4 % refined
    against 4.6 % measured, indoor 1.6 against 1.7 %)."""
    before, group = syn.load_or_render_sequence(half_rig, scenes.scene_config(kind), 2, syn.FIELD_PHOTOMETRIC,
                                                grid=GRID)
    scene, views = syn.SyntheticScene(scenes.scene_config(kind)), GreyViews(group.images)
    measured = {o.index: estimator.measure(views, o, 4.0) for o in half_bank.overlaps}
    refined = {o.index: estimator.refined_from(views, o, estimator.measure(before.images, o, 4.0).inverse_depth)
               for o in half_bank.overlaps}
    fresh, warm = (near_errors(half_rig, half_bank, estimator, group, scene, d) for d in (measured, refined))
    assert np.percentile(warm, 90) <= 1.15 * np.percentile(fresh, 90), (np.percentile(warm, 90),
                                                                        np.percentile(fresh, 90))
    assert np.median(warm) <= 1.15 * np.median(fresh)
    assert {d.source.max() for d in refined.values()} == {ACCEPTED}


def test_a_coarser_match_grid_still_measures_the_band_depth(half_rig, half_bank, estimator):
    """The correspondence on a 320-wide match grid under the 640-wide depth grid (`match_width`):
    fields resampled across grids, the refinement at the depth grid's resolution (measured: relative
    error median 0.84 % against 0.61 %, P90 9.5 % against 4.7 % on the flow grid's own)."""
    group, scene = first_group(half_rig, 'near'), syn.SyntheticScene(scenes.scene_config('near'))
    coarse = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank),
                            DepthParams(match_width=320))
    assert coarse.match_grid.width == 320 and coarse.flow_grid.width == estimator.flow_grid.width == 640
    first = half_bank.overlaps[0]
    assert coarse.flow_band(first).valid.shape[1] < estimator.flow_band(first).valid.shape[1]
    fine = relative_errors(half_rig, half_bank, estimator, group, scene, confident_only=False)
    errors = relative_errors(half_rig, half_bank, coarse, group, scene, confident_only=False)
    assert np.median(errors) <= min(0.012, 1.6 * np.median(fine))
    assert np.percentile(errors, 90) <= min(0.12, 2.5 * np.percentile(fine, 90))


@pytest.mark.parametrize('kind', ['near', 'indoor'])
def test_the_fast_flow_preset_measures_the_band_depth_about_as_well(half_rig, half_bank, estimator, kind):
    """`flow_preset` 'fine_fast' (no variational refinement, patches every 4 px; the photometric
    refinement after DIS does the fine work) against the default 'fine' on the same group
    (measured: relative error median and P90 12-14 % above 'fine''s on near and indoor)."""
    flow = dis_flow('fine_fast')
    assert (flow.getFinestScale(), flow.getVariationalRefinementIterations(), flow.getPatchStride()) == (0, 0, 4)
    group, scene = first_group(half_rig, kind), syn.SyntheticScene(scenes.scene_config(kind))
    fast = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank),
                          DepthParams(flow_preset='fine_fast'))
    fine, errors = (relative_errors(half_rig, half_bank, e, group, scene, confident_only=False)
                    for e in (estimator, fast))
    assert np.median(errors) <= 1.25 * np.median(fine)
    assert np.percentile(errors, 90) <= 1.25 * np.percentile(fine, 90)


def test_epipolar_texture_trusts_edges_across_the_epipolar_line_only():
    columns = np.indices((40, 40))[1]
    across = (128 + 40 * np.sin(0.8 * columns)).astype(np.uint8)  # vertical stripes
    along_x = np.broadcast_to(np.float32([1, 0]), (40, 40, 2))
    inner = (slice(8, 32), slice(8, 32))
    assert epipolar_texture(across, along_x, (5, 5))[inner].min() > 5.0
    assert epipolar_texture(across.T.copy(), along_x, (5, 5))[inner].max() < 1e-3  # stripes along the line
    along_y = np.broadcast_to(np.float32([0, 1]), (40, 40, 2))
    assert epipolar_texture(across.T.copy(), along_y, (5, 5))[inner].min() > 5.0


def test_shiftable_cost_windows_keep_a_match_beside_an_occluding_edge():
    rng = np.random.default_rng(3)
    a = rng.uniform(40, 220, (40, 80)).astype(np.float32)
    b = a.copy()
    b[:, 40:] = rng.uniform(40, 220, (40, 40))  # right of column 40 the views disagree (an occluder)
    weight = np.ones_like(a)
    fixed, shiftable = PhotometricCost(2.0, 3.0)(a, b, weight), PhotometricCost(2.0, 3.0, shift=4)(a, b, weight)
    beside = fixed[10:30, 36:40]  # matching pixels whose centred window reaches over the edge
    assert np.all(shiftable[10:30, 36:40] < 0.1 * beside)
    assert np.all(shiftable[10:30, 50:70] > 0.5 * fixed[10:30, 50:70].mean())  # no match stays no match


@pytest.mark.parametrize('calib', [None, 'docs/rigs/stacked_omni_1280x720.yaml'])
def test_epipolar_direction_follows_the_baseline_as_seen_from_the_band(half_bank, calib):
    """At the horizon the direction's vertical part is the baseline's part across the ray: none for
    cameras side by side (the built-in rig), about half for stacked cameras (8 cm up, 14 cm across)."""
    if calib is not None:
        half_bank = ProjectionBank(load_camchain(SOURCE_ROOT / calib).scaled(0.5), GRID)
    estimator = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank))
    horizon = GRID.height // 2
    for overlap in half_bank.overlaps:
        fb = estimator.flow_band(overlap)
        column = round(overlap.centre_column - fb.start) % GRID.width
        ray = GRID.rays()[horizon, round(overlap.centre_column) % GRID.width]
        baseline = half_bank.rig.cameras[overlap.right].center_body - half_bank.rig.cameras[overlap.left].center_body
        across = baseline - (baseline @ ray) * ray
        for side in (0, 1):
            direction = fb.epipolar[side][horizon, column]
            assert np.isclose(np.linalg.norm(direction), 1.0, atol=1e-5)
            assert abs(abs(direction[1]) - abs(across[1]) / np.linalg.norm(across)) < 0.05, (overlap.index, side)


def test_field_photometry_keeps_the_depth_of_an_edge_only_wall(half_rig, half_bank, estimator):
    """Low flight under field gains, vignetting and noise: a wall whose only texture is the vertical
    edges of its windows. Texture across the weaker structure-tensor direction (no trust on any
    straight edge) left 14.7 % of the near band pixels off by > 10 %; along the epipolar line 10.5 %."""
    group = first_group(half_rig, 'low_flight')
    scene = syn.SyntheticScene(scenes.scene_config('low_flight'))
    assert np.mean(relative_errors(half_rig, half_bank, estimator, group, scene, confident_only=False) > 0.10) < 0.125


@pytest.mark.parametrize('kind', ['poles', 'indoor'])
def test_median_of_the_refined_map_removes_lone_outliers(half_rig, half_bank, estimator, kind):
    group = first_group(half_rig, kind)
    scene = syn.SyntheticScene(scenes.scene_config(kind))
    unfiltered, median_only = (DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank),
                                              DepthParams(refine_median=median, flat_filter_px=0.0))
                               for median in (0, 5))  # the median alone, without the untear filter after it
    before, after = (np.percentile(relative_errors(half_rig, half_bank, est, group, scene, confident_only=False), 90)
                     for est in (unfiltered, median_only))
    assert after <= 0.95 * before, (before, after)  # measured 12.2 -> 10.8 % (poles), 1.95 -> 1.79 % (indoor)


def test_sweep_refine_finds_a_sub_step_shift_under_a_gain_and_keeps_flat_pixels():
    rng = np.random.default_rng(5)
    texture = cv2.GaussianBlur(rng.uniform(20, 200, (80, 400)).astype(np.float32), (0, 0), 1.5)
    texture[:, 220:] = 90.0  # no texture (band columns 200 on): no minimum to find
    rows, cols = np.indices((80, 260), dtype=np.float32)
    cols += 20.0
    true_rel, px_per_rel = 0.037, 60.0  # the second camera's view moves 60 px per unit of rel

    def sample_pair(rel):
        first = cv2.remap(texture, cols, rows, cv2.INTER_LINEAR)
        second = cv2.remap(texture * 1.4 + 5.0, cols + (rel - true_rel) * px_per_rel, rows, cv2.INTER_LINEAR)
        return first, second

    s0 = np.full((80, 260), 0.5, np.float32)
    valid = np.ones_like(s0, bool)
    refined, moved = sweep_refine(sample_pair, s0, valid, steps=8, span=0.1, cost=PhotometricCost(2.0, 3.0),
                                   min_contrast=1e-3)
    textured = np.zeros_like(valid)
    textured[10:70, 10:180] = True
    assert np.median(np.abs(refined[textured] / 0.5 - 1 - true_rel)) < 0.002  # a fifth of a 1.25 % step
    assert moved[textured].mean() > 0.95
    flat = np.zeros_like(valid)
    flat[:, 220:] = True  # windows wholly on the flat part whatever the shift
    assert not moved[flat].any() and np.all(refined[flat] == 0.5)


def test_depth_search_finds_the_depth_the_flow_got_wrong(half_rig, half_bank, estimator):
    """Thin poles in front of a far background: the flow smears them, the search finds them."""
    group = first_group(half_rig, 'poles', syn.Photometric())
    scene = syn.SyntheticScene(scenes.scene_config('poles'))
    search_only, without = (DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank),
                                           params)
                            for params in (NO_PROPAGATION, replace(NO_PROPAGATION, search_depths=0)))
    share_off = [np.mean(relative_errors(half_rig, half_bank, est, group, scene, confident_only=False) > 0.10)
                 for est in (without, search_only)]
    assert share_off[1] <= 0.7 * share_off[0], share_off  # measured 16 % -> 8 %


def test_propagation_moves_an_occluders_depth_back_onto_its_side_of_the_edge():
    truth = np.where(np.arange(60) < 30, 0.5, 0.25).astype(np.float32)[None].repeat(20, 0)  # occluder | background
    start = truth.copy()
    start[:, 30:33] = 0.5  # the occluder's depth spread 3 px over the background
    start[5, 45] = 0.26  # a pixel only slightly off: no neighbour is clearly better

    def cost_at(s):
        return cv2.GaussianBlur(np.abs(s - truth), (0, 0), 0.7) + 0.01

    result = propagate(cost_at, start, ((0, 2), (0, -2), (0, 1), (0, -1)), gain=0.5, min_contrast=1e-3)
    assert np.array_equal(result[:, 30:33], truth[:, 30:33])
    assert result[5, 45] == pytest.approx(0.26) and np.array_equal(result[:, :30], truth[:, :30])


@pytest.mark.parametrize('kind', ['near', 'poles'])
def test_propagation_cuts_the_wrong_depths_beside_occluding_edges(half_rig, half_bank, estimator, kind):
    group = first_group(half_rig, kind)
    scene = syn.SyntheticScene(scenes.scene_config(kind))
    without = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank), NO_PROPAGATION)
    share_off = [np.mean(relative_errors(half_rig, half_bank, est, group, scene, confident_only=False) > 0.10)
                 for est in (without, estimator)]
    assert share_off[1] <= 0.9 * share_off[0], share_off  # measured 5.0 -> 4.0 % (near), 9.3 -> 7.6 % (poles)


def test_depth_search_takes_a_clear_better_minimum_only():
    depths = np.array([0.1, 0.2, 0.3, 0.4, 0.5], np.float32)
    costs = np.full((5, 1, 4), 1.0)
    costs[:, 0, 0] = [1.0, 1.0, 0.1, 1.0, 1.0]  # a clear minimum at 0.3, well below the estimate's cost
    costs[:, 0, 1] = [1.0, 1.0, 0.5, 1.0, 1.0]  # clear, but not much better than the estimate
    costs[:, 0, 2] = [0.11, 0.1, 0.1, 0.12, 0.1]  # better than the estimate, but no minimum stands out
    costs[:, 0, 3] = np.inf  # a camera does not see the point at any depth
    s0 = np.full((1, 4), 0.25, np.float32)
    cost0 = np.array([[1.0, 0.8, 1.0, 1.0]])
    start, taken = depth_search(costs, depths, s0, cost0, gain=0.3, distinct=0.5)
    assert taken.tolist() == [[True, False, False, False]]
    assert start.tolist() == [[pytest.approx(0.3), 0.25, 0.25, 0.25]]
    # on blank images the costs are rounding noise: a minimum of 1e-9 against 3e-9 is not a match
    noise = np.array([3e-9, 3e-9, 1e-9, 3e-9, 3e-9])[:, None, None]
    _, taken = depth_search(noise, depths, s0[:, :1], np.full((1, 1), 3e-9), gain=0.5, distinct=0.5, min_contrast=1e-4)
    assert not taken.any()


def test_steps_that_would_tear_on_a_flat_image_are_smoothed_and_steps_at_image_edges_kept(estimator):
    """A depth step in the middle of a band: on a flat image it is spread out (no tear), at an
    image edge it stays; far from it the map is untouched."""
    shape = (60, 80)
    inverse_depth = np.where(np.arange(shape[1]) < 40, 0.5, 0.25).astype(np.float32)[None].repeat(shape[0], 0)
    valid = np.ones(shape, bool)
    flat = np.full(shape, 0.4, np.float32)
    edge = np.where(np.arange(shape[1]) < 40, 0.2, 0.8).astype(np.float32)[None].repeat(shape[0], 0)
    smoothed = estimator._untorn(inverse_depth, flat, valid, offset=0.2)
    kept = estimator._untorn(inverse_depth, edge, valid, offset=0.2)
    assert np.abs(np.diff(smoothed, axis=1)).max() < 0.25 / 3  # the 0.25 step spread over more than 3 pixels
    assert np.array_equal(smoothed[:, :25], inverse_depth[:, :25]) and np.array_equal(smoothed[:, 55:],
                                                                                       inverse_depth[:, 55:])
    assert np.abs(kept - inverse_depth).max() < 0.01  # an occlusion edge the image shows
    # a rig whose camera sits at the body origin sees no parallax: nothing to smooth
    assert np.array_equal(estimator._untorn(inverse_depth, flat, valid, offset=0.0), inverse_depth)


def test_textureless_bands_fall_back_to_the_overlap_radius(half_rig, half_bank, estimator):
    group = first_group(half_rig, 'indoor')
    blank = [np.full_like(image, 120) for image in group.images]
    for overlap in half_bank.overlaps:
        depth = estimator.upsampled(overlap, estimator.measure(blank, overlap, 4.0))
        assert np.all(depth.source == FALLBACK), overlap.index
        np.testing.assert_allclose(depth.inverse_depth, 0.25, rtol=1e-4)
        source = estimator.measure(group.images, overlap, 4.0).source[band_rows(half_bank.grid, 60.0)]
        assert np.mean(source == FALLBACK) < 0.05 and np.mean(source == MEASURED) > 0.5, overlap.index


def band_change(a, b, bank):
    """Mean |a - b| (grey levels) over the overlap bands (72 px half-band, +-60 degrees)."""
    rows = band_rows(bank.grid, 60.0)
    half = scaled_px(72.0, bank.grid.width)
    cols = np.concatenate([band_columns(o.centre_column, half, bank.grid.width) for o in bank.overlaps])
    return float(np.abs(a[np.ix_(rows, cols)].astype(np.float32) - b[np.ix_(rows, cols)]).mean())


def still_run(formation, images, frames=8):
    """ERPs of a still rig: the same views with fresh sensor noise every group, jobs every group."""
    stitcher = ScheduledStitcher(formation, radius_every=1)
    rng = np.random.default_rng(5)
    erps = []
    try:
        for k in range(frames):
            noisy = [np.clip(im + rng.normal(0, 2.0, im.shape), 0, 255).astype(np.uint8) for im in images]
            erps.append(stitcher.process(Group(k, noisy)).erp)
            stitcher.wait_for_jobs()
    finally:
        stitcher.close()
    return formation, erps


def test_still_sequence_stays_within_the_flicker_bound_and_counts_updates(half_rig, half_bank):
    images = first_group(half_rig, 'indoor', syn.Photometric()).images
    depth, depth_erps = still_run(DepthFormation(half_bank, FormationParams(depth=DepthParams(depth_every=1))), images)
    _, ours_erps = still_run(make_formation('ours', half_bank), images)
    flicker = [band_change(a, b, half_bank) for a, b in zip(depth_erps[2:], depth_erps[3:])]
    noise = [band_change(a, b, half_bank) for a, b in zip(ours_erps[2:], ours_erps[3:])]
    # the depth maps add at most 15 % to the frame-to-frame change that the sensor noise alone makes
    assert np.mean(flicker) <= 1.15 * np.mean(noise), (flicker, noise)
    # every overlap: the first group's (taken at once) and one per later group but the last (its job
    # is accepted at the next group)
    assert depth.depth_updates == {o.index: 7 for o in half_bank.overlaps}
    assert depth.fast_updates == {o.index: 1 for o in half_bank.overlaps}
    assert depth.state()['depth_updates'] == depth.depth_updates


def test_a_new_map_is_taken_at_once_where_it_fits_the_images_clearly_better(half_rig, half_bank, estimator):
    group = first_group(half_rig, 'indoor')
    truth = true_measurements(estimator, true_inverse_depth(group.depth, estimator.depth_range))
    views = GreyViews(group.images)
    for overlap in half_bank.overlaps:
        right = truth[overlap.index].inverse_depth
        wrong = right * 1.15
        assert estimator.fits_better(views, overlap, right, wrong).mean() > 0.9, overlap.index
        assert estimator.fits_better(views, overlap, wrong, right).mean() < 0.05, overlap.index
    new = truth[0]
    old = new.inverse_depth * 1.1  # within the scene-change bound: blended, not taken at once
    better = np.zeros(old.shape, bool)
    better[:, : old.shape[1] // 2] = True
    smoothed = estimator.smoothed(new, old, better)
    assert not smoothed.fast
    assert np.allclose(smoothed.inverse_depth[better], new.inverse_depth[better])
    blend = old + estimator.params.smoothing * (new.inverse_depth - old)
    assert np.allclose(smoothed.inverse_depth[~better], blend[~better])


def test_depth_job_is_portable_and_its_result_is_accepted_like_radius_candidates(half_rig, half_bank):
    group = first_group(half_rig, 'indoor')
    formation = DepthFormation(half_bank)
    job = formation.depth_job(Group(0, group.images, index=0))
    assert isinstance(job, DepthJob) and job.portable and job.overlaps == (0, 1, 2, 3)  # none estimated yet: all
    result = pickle.loads(pickle.dumps(job))()  # what a job process runs
    assert isinstance(result, DepthResult) and result.source_index == 0
    assert set(result.depths) == {o.index for o in half_bank.overlaps}
    assert set(result.patches) == {(o.index, c) for o in half_bank.overlaps for c in (o.left, o.right)}
    before = [layer.map1.copy() for layer in formation.layers]
    assert formation.radius_job(Group(0, group.images, index=1)) is not None  # the fallback, until depth is there
    formation.accept(result, 1)
    assert formation.radius_job(Group(0, group.images, index=5)) is None  # the idle CPU goes to the depth jobs
    # a camera at the body origin sees each ERP ray the same way at any depth: only the others change
    moved = [np.linalg.norm(c.center_body) > 1e-9 for c in half_rig.cameras]
    assert [not np.array_equal(b, layer.map1) for b, layer in zip(before, formation.layers)] == moved
    assert formation.depth_updates == {o.index: 1 for o in half_bank.overlaps}
    assert formation.render(group.images).shape == (*half_bank.grid.shape, 3)


def test_depth_jobs_take_the_overlaps_whose_estimate_is_depth_every_groups_old(half_bank):
    formation = DepthFormation(half_bank, FormationParams(depth=DepthParams(depth_every=3)))
    images = [np.zeros((c.height, c.width, 3), np.uint8) for c in half_bank.rig.cameras]
    group = Group(0, images, index=0)
    assert formation.depth_job(group).overlaps == (0, 1, 2, 3)
    formation._estimated_at[2] = -5  # as if its last estimate had been taken earlier
    jobs = {k: job.overlaps for k in range(1, 7) if (job := formation.depth_job(Group(0, images, index=k)))}
    assert jobs == {1: (2,), 3: (0, 1, 3), 4: (2,), 6: (0, 1, 3)}
    assert formation.radius_job(group) is not None  # no depth accepted yet: radius candidates are the fallback


@pytest.mark.parametrize('measure_every, moved_m, refined', [(3, 0.05, [True, True, False, True, True, False, True]),
                                                             (1, 0.0, [False] * 7), (3, 0.5, [False] * 7),
                                                             (3, None, [False] * 7)])
def test_depth_jobs_refine_between_measurements_while_the_rig_moves_little(half_bank, measure_every, moved_m, refined):
    """At most `measure_every` - 1 refinements in a row, each within `refine_motion_m` (0.1 m) of the
    accepted map's pose; no pose (`moved_m` None), no refinement."""
    formation = DepthFormation(half_bank, FormationParams(depth=DepthParams(depth_every=1,
                                                                            measure_every=measure_every)))
    images = [np.zeros((c.height, c.width, 3), np.uint8) for c in half_bank.rig.cameras]
    pose = None if moved_m is None else Pose(p_world_body=np.array([moved_m, 0.0, 0.0]))
    overlaps = {o.index for o in half_bank.overlaps}
    assert formation.depth_job(Group(0, images, index=0, pose=pose)).refined == frozenset()  # nothing to refine
    flat = np.full((4, 4), 0.25, np.float32)
    formation.depths = {p: OverlapDepth(flat, flat, flat.astype(np.uint8)) for p in overlaps}  # as if accepted
    formation.depth_poses = {p: Pose() for p in overlaps}
    jobs = [formation.depth_job(Group(0, images, index=k, pose=pose)) for k in range(1, 8)]
    assert [job.refined == overlaps for job in jobs] == refined
    assert all(not job.refined or job.refined == overlaps for job in jobs)


def test_depth_job_cost_leaves_out_the_geometry_its_first_run_builds(half_rig, half_bank, monkeypatch):
    """A fresh estimator builds its geometry (~2 s at 1280x640) in its first job: a clock that the
    geometry advances by 100 s must not show in the job's CPU figure."""
    clock = [0.0]
    monkeypatch.setattr(depth_jobs.time, 'thread_time', lambda: clock[0])
    fresh = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank))
    build = fresh.output_band

    def timed_build(overlap):
        clock[0] += 100.0 * (overlap.index not in fresh._output_bands)
        return build(overlap)

    monkeypatch.setattr(fresh, 'output_band', timed_build)
    group = first_group(half_rig, 'indoor')
    result = DepthJob(fresh, 0, tuple(group.images), tuple(o.index for o in half_bank.overlaps))()
    assert clock[0] == 100.0 * len(half_bank.overlaps) and result.cpu_s == 0.0


def test_warm_up_builds_the_depth_geometry_of_the_estimator_a_job_process_rebuilds(half_bank):
    params = DepthParams(depth_every=7)  # a recipe of its own: nothing cached yet
    formation = DepthFormation(half_bank, FormationParams(depth=params))
    warm_up = pickle.loads(pickle.dumps(formation.warm_up_jobs()['depth']))  # as a job process receives it
    rebuilt = warm_up.depth
    assert rebuilt is not formation.depth and not rebuilt._output_bands
    warm_up()
    assert set(rebuilt._output_bands) == {o.index for o in half_bank.overlaps}
    job = formation.depth_job(Group(0, [np.zeros((c.height, c.width, 3), np.uint8) for c in half_bank.rig.cameras]))
    assert pickle.loads(pickle.dumps(job)).depth is rebuilt  # the first estimate finds the tables built


def test_assembled_depth_method_takes_its_cadence_flow_grid_and_refinement_from_the_settings(half_bank):
    settings = {'method': 'depth', 'depth_every': 3, 'radius_every': 1, 'depth_flow_width': 320,
                'depth_refine_steps': 0, 'erp_width': half_bank.grid.width, 'erp_height': half_bank.grid.height,
                'job_runner': 'thread'}
    pipeline = assemble(settings, rig=half_bank.rig, bank=half_bank)
    try:
        formation = pipeline.routing.formation
        assert isinstance(formation, DepthFormation)
        assert formation.depth.params.depth_every == 3 and formation.depth.flow_grid.width == 320
        assert formation.depth.params.refine_steps == 0
        images = [np.zeros((c.height, c.width, 3), np.uint8) for c in half_bank.rig.cameras]
        depth_turns = [k for k in range(10) if formation.depth_job(Group(0, images, index=k)) is not None]
        assert depth_turns == [0, 3, 6, 9]
        assert pipeline.make_formation('depth').depth_params == formation.depth_params  # runtime method change
    finally:
        pipeline.close()


@pytest.mark.parametrize('calib', [None, 'docs/rigs/ds_960x960.yaml'])
def test_resampling_table_gives_where_each_camera_sees_the_point_within_a_hundredth_of_a_pixel(half_bank, calib):
    rig = half_bank.rig if calib is None else load_camchain(str(SOURCE_ROOT / calib)).scaled(0.5)
    rig_bank = half_bank if calib is None else ProjectionBank(rig, GRID)
    estimator = DepthEstimator(rig, GRID, rig_bank.overlaps, depth_range(rig_bank))
    rng = np.random.default_rng(3)
    for overlap in estimator.overlaps:
        band, fb = estimator.output_band(overlap), estimator.flow_band(overlap)
        s = rng.uniform(estimator.s_min, estimator.s_max, band.coarse_rays.shape[:2]).astype(np.float32)
        for side, camera in enumerate((overlap.left, overlap.right)):
            centre = rig.cameras[camera].center_body
            direction = band.coarse_rays / s[..., None].astype(np.float64) - centre
            direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
            b = direction @ centre  # the point's direction from the camera centre, met on the 30 m sphere
            exact = estimator.flow_grid.pixels(centre + (-b + np.sqrt(b * b + 900.0 - centre @ centre))[..., None]
                                               * direction)
            middle = fb.valid.shape[1] / 2
            exact_x = np.mod(exact[..., 0] - fb.start - middle + GRID.width / 2, GRID.width) - GRID.width / 2 + middle
            x, y = band.seen_at[side].at(s)
            assert np.abs(x - exact_x).max() < 0.011 and np.abs(y - exact[..., 1]).max() < 0.011


@pytest.mark.parametrize('settings, named', [({'depth_every': 0}, 'depth_every'),
                                             ({'flow_preset': 'slow'}, 'flow_preset'),
                                             ({'refine_span': 1.5}, 'refine_span'),
                                             ({'refine_median': 7}, 'refine_median'),
                                             ({'search_depths': 1}, 'search_depths'),
                                             ({'search_step': 0}, 'search_step'),
                                             ({'match_width': 32}, 'match_width'),
                                             ({'propagate_px': (4.0, 0.0)}, 'propagate_px'),
                                             ({'propagate_vertical_px': (-1.0,)}, 'propagate_vertical_px'),
                                             ({'propagate_gain': 1.5}, 'propagate_gain')])
def test_depth_params_refuse_nonsense_naming_the_setting(settings, named):
    with pytest.raises(ValueError, match=named):
        DepthParams(**settings)


@pytest.mark.parametrize('kind', ['far', 'low_flight'])
def test_a_background_beyond_the_banks_farthest_radius_is_placed_at_its_depth(half_rig, half_bank, estimator, kind):
    """The estimate reaches 1 km (methods.depth.FAR_DEPTH_M), not the bank's farthest radius (30 m),
    which would misplace every farther textured point by its parallax at 30 m."""
    group = first_group(half_rig, kind)
    scene = syn.SyntheticScene(scenes.scene_config(kind))
    rows, pooled = band_rows(half_bank.grid, 60.0), []
    for overlap in half_bank.overlaps:
        depth = estimator.upsampled(overlap, estimator.measure(group.images, overlap, 4.0))
        band = estimator.output_band(overlap)
        true_depth = group.depth[:, band.columns]
        beyond = (true_depth > 60.0) & np.isfinite(true_depth) & (depth.confidence >= 0.5)
        beyond &= seen_by_both(scene, group.pose, half_rig, overlap, band.rays, true_depth)
        pooled.append(np.abs(depth.inverse_depth - 1.0 / true_depth)[rows][beyond[rows]])
    error = np.concatenate(pooled)
    assert error.size > 500, error.size
    # clamped at 30 m it is at least 1/30 - 1/60 (0.022 on both scenes); 0.0025 and 0.0055 reaching 1 km
    assert np.median(error) < 0.5 * (1 / 30 - 1 / 60), np.median(error)
