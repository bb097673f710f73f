"""The depth estimate's numba kernels (core.formation.estimate.depth.kernels) against numpy
references, and its projection tables against the exact projection."""
import cv2
import numpy as np
import pytest

from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.kernels import (
    INVALID,
    table_lookup,
    tabled_difference,
    tabled_maps,
    transported_map,
    triangulated_inverse_depth,
)
from openpano_ros.core.formation.estimate.depth.numerics import project_body_points
from openpano_ros.core.formation.methods.depth import depth_range
from openpano_ros.core.geometry.erp import wrapped_column_delta
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.paths import SOURCE_ROOT

S_MIN, S_MAX = 1 / 30, 1.0


def linear_reference(table, s):
    """numpy: the rows of table (K, N, C) interpolated at s (N,) over [S_MIN, S_MAX]; the two depths around s."""
    position = (np.clip(s.astype(np.float64), S_MIN, S_MAX) - S_MIN) * ((len(table) - 1) / (S_MAX - S_MIN))
    below = np.minimum(position.astype(np.intp), len(table) - 2)
    frac = (position - below)[:, None]
    index = np.arange(len(s))
    return (1 - frac) * table[below, index] + frac * table[below + 1, index], below, frac[:, 0]


def bilinear_reference(image, x, y):
    """numpy: image at (x, y), bilinear, coordinates clamped to the image."""
    height, width = image.shape
    x, y = np.clip(x, 0, width - 1), np.clip(y, 0, height - 1)
    x0, y0 = np.minimum(x.astype(int), width - 2), np.minimum(y.astype(int), height - 2)
    fx, fy = x - x0, y - y0
    top = (1 - fx) * image[y0, x0] + fx * image[y0, x0 + 1]
    bottom = (1 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]
    return (1 - fy) * top + fy * bottom


@pytest.fixture
def tables():
    rng = np.random.default_rng(5)
    xy = np.cumsum(rng.uniform(0.0, 3.0, (17, 500, 2)), axis=0).astype(np.float32) + 5.0
    valid = rng.uniform(size=(17, 500)) > 0.1
    s = rng.uniform(S_MIN - 0.05, S_MAX + 0.05, 500).astype(np.float32)  # beyond the range too: clipped
    s[:17] = np.linspace(S_MIN, S_MAX, 17)  # exactly at the table's depths
    return xy, valid, s


def test_table_lookup_is_the_linear_interpolation_between_the_tables_depths(tables):
    xy, _, s = tables
    expected, _, _ = linear_reference(xy, s)
    assert np.abs(table_lookup(xy, s, S_MIN, S_MAX) - expected).max() < 1e-4


def test_tabled_maps_are_valid_where_both_depths_around_s_are(tables):
    xy, valid, s = tables
    expected, below, frac = linear_reference(xy, s)
    index = np.arange(len(s))
    seen = (valid[below, index] | (frac == 1)) & (valid[below + 1, index] | (frac == 0))
    x, y, ok = tabled_maps(xy, valid, s, S_MIN, S_MAX)
    assert np.array_equal(ok, seen) and 0 < seen.mean() < 1
    assert np.abs(x[seen] - expected[seen, 0]).max() < 1e-4 and np.abs(y[seen] - expected[seen, 1]).max() < 1e-4
    assert np.all(x[~seen] == INVALID) and np.all(y[~seen] == INVALID)


def test_tabled_difference_samples_both_images_bilinearly_where_both_cameras_see(tables):
    xy, valid, s = tables
    rng = np.random.default_rng(6)
    image_a, image_b = rng.uniform(0, 5, (2, 16, 20)).astype(np.float32)
    xy_b = (xy[:, ::-1] * 0.9).copy()  # another camera's table
    valid_b = valid[:, ::-1].copy()
    xa, ya, ok_a = tabled_maps(xy, valid, s, S_MIN, S_MAX)
    xb, yb, ok_b = tabled_maps(xy_b, valid_b, s, S_MIN, S_MAX)
    both = ok_a & ok_b
    expected = np.where(both, bilinear_reference(image_a, xa, ya) - bilinear_reference(image_b, xb, yb), 0.0)
    difference, weight = tabled_difference(image_a, xy, valid, image_b, xy_b, valid_b, s, S_MIN, S_MAX)
    assert np.array_equal(weight, both.astype(np.float32))
    assert np.abs(difference - expected).max() < 1e-4
    assert (xa[both] > 20).any()  # some coordinates beyond the image: clamped (edges replicated)


@pytest.mark.parametrize('calib', [None, 'docs/rigs/ds_960x960.yaml'])
def test_projection_tables_give_where_each_camera_sees_the_point_within_two_hundredths_of_a_pixel(half_bank, calib):
    rig = half_bank.rig if calib is None else load_camchain(str(SOURCE_ROOT / calib)).scaled(0.5)
    rig_bank = half_bank if calib is None else ProjectionBank(rig, half_bank.grid)
    estimator = DepthEstimator(rig, half_bank.grid, rig_bank.overlaps, depth_range(rig_bank))
    rng = np.random.default_rng(4)
    for overlap in estimator.overlaps:
        band = estimator.output_band(overlap)
        s = rng.uniform(estimator.s_min, estimator.s_max, band.coarse_rays.shape[:2]).astype(np.float32)
        for side, camera in enumerate((overlap.left, overlap.right)):
            x, y, valid = band.projection[side].at(s)
            ex, ey, exact_valid = project_body_points(rig.cameras[camera], band.coarse_rays / s[..., None])
            assert not (valid & ~exact_valid).any() and valid.sum() >= 0.99 * exact_valid.sum()
            assert np.hypot(x - ex, y - ey)[valid].max() < 0.02


def transported_reference(grid, rays, start, inverse_depth, rotation, translation, iterations):
    """numpy: the fixed point of `transported_map` with the ERP grid's own pixel function and cv2.remap."""
    middle, s = inverse_depth.shape[1] / 2, inverse_depth
    for _ in range(iterations):
        seen = (rays / s[..., None]) @ rotation.T + translation
        direction = seen / np.linalg.norm(seen, axis=-1, keepdims=True)
        pixels = grid.pixels(direction)
        column = wrapped_column_delta(pixels[..., 0], start + middle, grid.width) + middle
        s_source = cv2.remap(inverse_depth, column.astype(np.float32), pixels[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        s = (1.0 / np.linalg.norm(direction / s_source[..., None] - translation, axis=-1)).astype(np.float32)
    return s


def test_transported_map_is_the_fixed_point_of_the_numpy_reference(half_bank):
    estimator = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank))
    overlap = estimator.overlaps[1]
    band, grid = estimator.output_band(overlap), estimator.flow_grid
    rows, cols = np.indices(band.coarse_rays.shape[:2])
    inverse_depth = (0.2 + 0.1 * np.sin(cols / 7.0) + 0.3 * (rows > 100)).astype(np.float32)  # a step: an edge
    angle = np.radians(2.0)
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    translation = np.array([0.3, -0.05, 0.2])
    expected = transported_reference(grid, band.coarse_rays, band.coarse_columns[0], inverse_depth, rotation,
                                     translation, 3)
    moved = transported_map(band.coarse_rays, inverse_depth, rotation, translation, float(band.coarse_columns[0]),
                            grid.width, grid.height, grid.vertical_span, 3)
    assert np.abs(moved - inverse_depth).max() > 0.05  # the motion moves the map
    relative = np.abs(moved - expected) / expected
    # cv2.remap rounds positions to 1/32 px: apart from the few pixels read across the step, within 0.1 %
    assert np.percentile(relative, 95) < 1e-3 and np.mean(relative > 0.01) < 0.01


def triangulation_reference(centre_a, rays_a, centre_b, rays_b):
    """numpy: midpoints of the closest approach of unit rays from two centres; whether they converge in front."""
    w0 = centre_a - centre_b
    c = np.sum(rays_a * rays_b, axis=-1)
    d, e = rays_a @ w0, rays_b @ w0
    denom = 1.0 - c * c
    with np.errstate(divide='ignore', invalid='ignore'):
        t_a, t_b = (c * e - d) / denom, (e - c * d) / denom
    ok = (denom > 1e-12) & (t_a > 0) & (t_b > 0)
    return 0.5 * (centre_a + t_a[..., None] * rays_a + centre_b + t_b[..., None] * rays_b), ok


def test_triangulated_inverse_depth_is_the_midpoint_of_closest_approach():
    rng = np.random.default_rng(3)
    centre_a, centre_b = np.array([0.05, 0.0, 0.02]), np.array([-0.04, 0.01, 0.03])
    points = rng.uniform(-6, 6, (40, 30, 3))
    points[0, :5] = centre_a + 1e-3  # nearly on camera a: clipped to the nearest inverse depth
    rays_a = (points - centre_a) / np.linalg.norm(points - centre_a, axis=-1, keepdims=True)
    rays_b = 2.5 * (points - centre_b) + rng.normal(0, 0.05, points.shape)  # not unit, slightly off
    rays_b[0, :5] = points[0, :5] - centre_b
    rays_b[1, :7] = -rays_b[1, :7]  # behind camera b: no convergence
    rays_a[2, :3] = rays_b[2, :3] = (0.0, 0.0, 1.0)  # parallel: none either
    s = triangulated_inverse_depth(centre_a, rays_a.astype(np.float32), centre_b, rays_b.astype(np.float32),
                                   S_MIN, S_MAX)
    unit_a, unit_b = (r.astype(np.float32).astype(np.float64) for r in (rays_a, rays_b))
    unit_a, unit_b = (r / np.linalg.norm(r, axis=-1, keepdims=True) for r in (unit_a, unit_b))
    mid, ok = triangulation_reference(centre_a, unit_a, centre_b, unit_b)
    expected = np.where(ok, np.clip(1 / np.linalg.norm(mid, axis=-1), S_MIN, S_MAX), S_MIN)
    assert not ok[1, :7].any() and not ok[2, :3].any() and ok.mean() > 0.9 and (expected[0, :5] == S_MAX).all()
    assert np.abs(s - expected).max() < 1e-6


def test_triangulated_inverse_depth_of_far_points_is_not_lost_to_float32_rounding():
    """At 25 m the rays of a 9 cm baseline are 4 mrad apart: normalized in float32 their depth would
    be off by up to ~1 %."""
    rng = np.random.default_rng(4)
    centre_a, centre_b = np.array([0.05, 0.0, 0.02]), np.array([-0.04, 0.01, 0.03])
    directions = rng.normal(size=(20, 50, 3))
    points = 25.0 * directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    rays = [((points - c) / np.linalg.norm(points - c, axis=-1, keepdims=True)).astype(np.float32)
            for c in (centre_a, centre_b)]
    s = triangulated_inverse_depth(centre_a, rays[0], centre_b, rays[1], 0.02, 1.0)
    assert np.abs(s * 25.0 - 1).max() < 1e-3
