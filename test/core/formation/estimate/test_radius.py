"""Radius selection against rig-geometry ground truth (exact matches and rendered spheres)."""
from dataclasses import replace

import cv2
import numpy as np
import pytest

from openpano_ros.core.formation.estimate.radius import (
    RadiusParams,
    RadiusSelector,
    mutual_matches,
    overlap_image_masks,
    radius_scores,
)
from openpano_ros.core.formation.estimate.temporal_policy import RadiusHysteresis
from openpano_ros.core.geometry.erp import ErpGrid, angles_to_rays, band_columns, wrapped_column_delta
from openpano_ros.core.geometry.projection_bank import RADIUS_BANK_M, ProjectionBank

GRID = ErpGrid(640, 320)


@pytest.fixture(scope='module')
def selector(half_rig, half_bank):
    return RadiusSelector(half_rig, half_bank)


def nearest_in_inverse_depth(distance):
    return min(RADIUS_BANK_M, key=lambda r: abs(1 / r - 1 / distance))


def project(camera, points):
    """Delivered pixels of body points (independent of the module under test)."""
    cam_points = points @ camera.T_cam_body[:3, :3].T + camera.T_cam_body[:3, 3]
    uv, ok = camera.model.project(cam_points)
    ok &= camera.model.in_image(uv)
    if camera.upside_down:
        uv = np.stack([camera.width - 1 - uv[:, 0], camera.height - 1 - uv[:, 1]], axis=-1)
    return uv, ok


def overlap_points(overlap, distance, n, rng, half_columns=40):
    """Points at `distance` from the body origin inside the overlap band."""
    u = overlap.centre_column + rng.uniform(-half_columns, half_columns, n)
    v = rng.uniform(0.3, 0.7, n) * (GRID.height - 1)
    theta, phi = GRID.angles(u, v)
    return distance * angles_to_rays(theta, phi)


def exact_matches(rig, overlap, distance, n=60, noise_px=0.3, seed=0):
    rng = np.random.default_rng(seed)
    points = overlap_points(overlap, distance, n, rng)
    uv_l, ok_l = project(rig.cameras[overlap.left], points)
    uv_r, ok_r = project(rig.cameras[overlap.right], points)
    ok = ok_l & ok_r
    assert ok.sum() >= 0.9 * n
    uv_l = uv_l[ok] + rng.normal(0, noise_px, (ok.sum(), 2))
    uv_r = uv_r[ok] + rng.normal(0, noise_px, (ok.sum(), 2))
    return uv_l, uv_r, points[ok]


def texture(width, height, seed=1):
    rng = np.random.default_rng(seed)
    tex = np.zeros((height, width, 3), np.float32)
    for sigma, amplitude in ((1.5, 1.0), (4.0, 1.5), (12.0, 2.0)):
        noise = cv2.GaussianBlur(rng.normal(0, 1, (height, width, 3)).astype(np.float32), (0, 0), sigma)
        tex += amplitude * noise / noise.std()
    tex = (tex - tex.mean()) / tex.std()
    return np.clip(128 + 45 * tex, 0, 255).astype(np.uint8)


def render_sphere(camera, tex, radius):
    """Delivered image of a textured sphere |x| = radius (texture is an ERP of the sphere)."""
    tex_grid = ErpGrid(tex.shape[1], tex.shape[0])
    us, vs = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    rays_cam, valid = camera.model.unproject(np.stack([us, vs], axis=-1))  # calibrated pixels
    rays = rays_cam.reshape(-1, 3) @ camera.T_cam_body[:3, :3]
    centre = camera.center_body
    b = rays @ centre
    tau = -b + np.sqrt(b * b + radius ** 2 - centre @ centre)
    erp = tex_grid.pixels(centre + tau[:, None] * rays).reshape(camera.height, camera.width, 2)
    image = cv2.remap(tex, erp[..., 0].astype(np.float32), erp[..., 1].astype(np.float32),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    image[~valid] = 0
    return image[::-1, ::-1].copy() if camera.upside_down else image


@pytest.fixture(scope='module')
def sphere_images(half_rig):
    tex = texture(2 * GRID.width, 2 * GRID.height)
    return {r: [render_sphere(cam, tex, r) for cam in half_rig.cameras] for r in (2.0,)}


# -- pure scoring -------------------------------------------------------------------------------

def test_radius_scores_vanish_at_the_true_radius(half_rig, half_bank):
    overlap = half_bank.overlaps[1]
    cam_l, cam_r = half_rig.cameras[overlap.left], half_rig.cameras[overlap.right]
    points = overlap_points(overlap, 4.0, 50, np.random.default_rng(2))
    rays_l = points - cam_l.center_body
    rays_r = points - cam_r.center_body
    rays_l /= np.linalg.norm(rays_l, axis=1, keepdims=True)
    rays_r /= np.linalg.norm(rays_r, axis=1, keepdims=True)
    scores, counts = radius_scores(rays_l, cam_l.center_body, rays_r, cam_r.center_body, GRID, RADIUS_BANK_M)
    assert scores[4.0] < 1e-6
    assert all(counts[r] == 50 for r in RADIUS_BANK_M)
    # wrong radii leave a parallax of several pixels (baseline ~0.2 m), growing with 1/r error
    assert 2.0 < scores[12.0] < scores[30.0] and 4.0 < scores[2.0] < scores[1.0]


@pytest.mark.parametrize('distance', [1.5, 3.0, 8.0, 25.0])
@pytest.mark.parametrize('overlap_index', [0, 1, 2, 3])
def test_feature_candidate_selects_nearest_inverse_depth(half_rig, half_bank, selector, distance, overlap_index):
    overlap = half_bank.overlaps[overlap_index]
    expected = nearest_in_inverse_depth(distance)
    uv_l, uv_r, _ = exact_matches(half_rig, overlap, distance, seed=overlap_index)
    matches = selector.match_set(overlap, uv_l, uv_r)
    assert matches.n_inliers == len(uv_l)
    for current in (30.0, 1.0):
        candidate = selector.candidate_from_matches(overlap, matches, current)
        assert candidate.source == 'features'
        assert candidate.best == expected
        assert candidate.radius == expected
        if expected == current:
            assert candidate.keeps_current and candidate.improvement == 0.0
        else:
            assert candidate.improvement >= 0.18 * GRID.width / 1280
            assert candidate.improvement == pytest.approx(candidate.scores[current] - candidate.scores[expected])


def test_small_improvement_keeps_current(half_rig, half_bank, selector):
    # true distance 17 m: 12 m and 30 m layers differ by far less than 0.18 px at this width
    overlap = half_bank.overlaps[1]
    uv_l, uv_r, _ = exact_matches(half_rig, overlap, 17.0, noise_px=0.0)
    matches = selector.match_set(overlap, uv_l, uv_r)
    for current in (12.0, 30.0):
        candidate = selector.candidate_from_matches(overlap, matches, current)
        assert abs(candidate.scores[12.0] - candidate.scores[30.0]) < 0.09
        assert candidate.radius == current


def test_gross_matches_fit_no_layer_and_are_rejected(half_rig, half_bank, selector):
    overlap = half_bank.overlaps[2]
    uv_l, uv_r, _ = exact_matches(half_rig, overlap, 3.0, n=40)
    rng = np.random.default_rng(5)
    n_bad = 25  # > 35 % outliers: the 65th percentile would land on them without rejection
    bad_l = uv_l[:n_bad].copy()
    offset_v = rng.choice([-1, 1], n_bad) * rng.uniform(15, 40, n_bad)  # across the epipolar direction
    bad_r = uv_r[:n_bad] + np.stack([rng.uniform(-8, 8, n_bad), offset_v], 1)
    all_l, all_r = np.concatenate([uv_l, bad_l]), np.concatenate([uv_r, bad_r])
    matches = selector.match_set(overlap, all_l, all_r)
    assert len(matches) == len(all_l)
    assert matches.inliers[:len(uv_l)].all()
    assert not matches.inliers[len(uv_l):].any()
    candidate = selector.candidate_from_matches(overlap, matches, 30.0)
    assert candidate.n_matches == len(uv_l)
    assert candidate.radius == 4.0
    assert candidate.scores[4.0] < 2.0
    # the same matches without rejection: the score is dominated by the gross errors
    scores, _ = radius_scores(matches.rays_left, half_rig.cameras[overlap.left].center_body, matches.rays_right,
                              half_rig.cameras[overlap.right].center_body, GRID, RADIUS_BANK_M)
    assert scores[4.0] > 6.0


def test_few_matches_fall_back(half_rig, half_bank, selector, sphere_images):
    overlap = half_bank.overlaps[1]
    uv_l, uv_r, _ = exact_matches(half_rig, overlap, 2.0, n=7, noise_px=0.0)
    matches = selector.match_set(overlap, uv_l, uv_r)
    assert matches.n_inliers < 8
    none = selector.candidate_from_matches(overlap, matches, 30.0, images=None)
    assert none.source == 'none' and none.radius == 30.0 and none.scores is None
    photometric = selector.candidate_from_matches(overlap, matches, 30.0, images=sphere_images[2.0])
    assert photometric.source == 'photometric'
    assert photometric.n_matches == len(uv_l)


@pytest.mark.parametrize('overlap_index', [0, 3])
def test_photometric_fallback_selects_sphere_after_two_confirmations(half_rig, half_bank, selector, sphere_images,
                                                                     overlap_index):
    overlap = half_bank.overlaps[overlap_index]  # overlap 3 straddles the ERP seam (column 0)
    images = sphere_images[2.0]
    scores = selector.photometric_scores(overlap, images)
    assert min(scores, key=scores.get) == 2.0
    assert scores[2.0] < 0.5 * min(s for r, s in scores.items() if r != 2.0)
    empty = selector.match_set(overlap, np.zeros((0, 2)), np.zeros((0, 2)))
    candidate = selector.candidate_from_matches(overlap, empty, 30.0, images)
    assert candidate.source == 'photometric' and candidate.radius == 2.0
    state = RadiusHysteresis('ours', 30.0)
    assert state.observe(candidate, group=5) is None
    assert state.radius == 30.0
    event = state.observe(candidate, group=10)
    assert event is not None and event.kind == 'confirmed' and event.to_radius == 2.0
    assert state.radius == 2.0


def test_photometric_uses_injected_cost(half_rig, half_bank, sphere_images):
    calls = []

    def cost(a, b, valid):
        calls.append(a.shape)
        return np.full(valid.shape, 0.25, np.float32)

    selector = RadiusSelector(half_rig, half_bank, cost_fn=cost)
    scores = selector.photometric_scores(half_bank.overlaps[0], sphere_images[2.0])
    assert len(calls) == len(RADIUS_BANK_M)
    assert calls[0][:2] == (GRID.height, len(band_columns(0, 72 * 0.5, GRID.width)))
    assert all(s == 0.25 for s in scores.values())
    empty = selector.match_set(half_bank.overlaps[0], np.zeros((0, 2)), np.zeros((0, 2)))
    candidate = selector.candidate_from_matches(half_bank.overlaps[0], empty, 30.0, sphere_images[2.0])
    assert candidate.source == 'photometric' and candidate.keeps_current  # no improvement


# -- masks and SIFT end to end ------------------------------------------------------------------

def test_overlap_masks_see_the_band(half_rig, half_bank):
    overlap = half_bank.overlaps[1]
    mask_l, mask_r = overlap_image_masks(half_rig, half_bank, overlap, band_px=60.0)
    for camera, mask in ((half_rig.cameras[overlap.left], mask_l), (half_rig.cameras[overlap.right], mask_r)):
        assert 0.05 < mask.mean() < 0.4
        vs, us = np.nonzero(mask)
        pick = np.random.default_rng(0).choice(len(us), 200, replace=False)
        rays_cam, ok = camera.model.unproject(np.stack([us[pick], vs[pick]], -1).astype(float))
        columns = GRID.pixels(rays_cam @ camera.T_cam_body[:3, :3])[:, 0]  # directions ~ 30 m points
        assert np.abs(wrapped_column_delta(columns, overlap.centre_column, GRID.width)).max() < 63
    # an upside-down camera gets the rotated mask
    flipped = replace(half_rig, cameras=tuple(replace(c, upside_down=(i == overlap.right))
                                         for i, c in enumerate(half_rig.cameras)))
    _, mask_flipped = overlap_image_masks(flipped, ProjectionBank(flipped, GRID), overlap, band_px=60.0)
    assert np.mean(mask_flipped != mask_r[::-1, ::-1]) < 0.002


def test_mutual_matches_are_cross_checked():
    rng = np.random.default_rng(0)
    a = rng.random((30, 128), dtype=np.float32)
    b = np.concatenate([a[:20] + 0.01 * rng.random((20, 128), dtype=np.float32),
                        rng.random((15, 128), dtype=np.float32)])
    pairs = mutual_matches(a, b)
    assert {tuple(p) for p in pairs[:20]} >= {(i, i) for i in range(20)}
    bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(a, b)
    assert {(m.queryIdx, m.trainIdx) for m in bf} == {tuple(p) for p in pairs}
    assert len(mutual_matches(a, None)) == 0


def test_sift_estimate_finds_sphere_radius(half_rig, half_bank, selector, sphere_images):
    candidates = selector.estimate(sphere_images[2.0], {p.index: 30.0 for p in half_bank.overlaps}, source_group=7)
    assert set(candidates) == {p.index for p in half_bank.overlaps}
    for candidate in candidates.values():
        assert candidate.source == 'features'
        assert candidate.n_matches >= 50
        assert candidate.radius == 2.0
        assert candidate.scores[2.0] < 0.6
        assert candidate.improvement > 3.0
        assert candidate.source_group == 7
        left, right = candidate.matches.controls(2.0)
        assert len(left) == candidate.n_matches


def test_sift_estimate_with_upside_down_camera(half_rig):
    cams = tuple(replace(c, upside_down=(i == 1)) for i, c in enumerate(half_rig.cameras))
    flipped = replace(half_rig, cameras=cams)
    bank = ProjectionBank(flipped, GRID)
    tex = texture(2 * GRID.width, 2 * GRID.height, seed=3)
    images = [render_sphere(cam, tex, 4.0) for cam in flipped.cameras]
    candidates = RadiusSelector(flipped, bank, RadiusParams(detect_scale=1.0)).estimate(images, {})
    for overlap in bank.overlaps:
        assert candidates[overlap.index].source == 'features'
        assert candidates[overlap.index].radius == 4.0, overlap


def test_params_validation():
    with pytest.raises(ValueError, match='percentile'):
        RadiusParams(percentile=65)
    with pytest.raises(ValueError, match='detect_scale'):
        RadiusParams(detect_scale=2.0)
