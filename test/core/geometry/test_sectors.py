"""Perspective sectors from the ERP: directions against the ERP geometry, wrap, FOV, size."""
import numpy as np
import pytest

from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.sectors import SectorSampler


def _longitude_erp(grid):
    """ERP whose red channel is the column index mod 256 and green the row (exact truth)."""
    u, v = np.meshgrid(np.arange(grid.width), np.arange(grid.height))
    return np.dstack([u % 256, v % 256, np.full_like(u, 99)]).astype(np.uint8)


def test_view_centres_look_at_their_yaw():
    grid = ErpGrid(1024, 256)
    sampler = SectorSampler(grid, count=8, fov_deg=90, size=(65, 49))
    erp = _longitude_erp(grid)
    assert [v.yaw_deg for v in sampler.views] == [0, 45, 90, 135, 180, 225, 270, 315]
    for view, image in zip(sampler.views, sampler.render(erp)):
        assert image.shape == (49, 65, 3)
        centre_column = grid.column_of(np.radians(view.yaw_deg) if view.yaw_deg <= 180
                                       else np.radians(view.yaw_deg - 360))
        assert abs(int(image[24, 32, 0]) - round(centre_column) % 256) <= 1
        assert abs(int(image[24, 32, 1]) - (grid.height - 1) / 2) <= 1


def test_yaw_90_looks_right_and_pixels_match_erp_geometry():
    grid = ErpGrid(720, 360)
    width, height, fov = 80, 60, 70.0
    sampler = SectorSampler(grid, count=4, fov_deg=fov, size=(width, height))
    erp = np.random.default_rng(1).integers(0, 256, (*grid.shape, 3), dtype=np.uint8)
    view = sampler.render_one(erp, 1)  # yaw 90 deg
    f = (width / 2) / np.tan(np.radians(fov / 2))
    for x, y in [(0, 0), (79, 10), (40, 30), (5, 59)]:
        ray = np.array([(x - (width - 1) / 2) / f, (y - (height - 1) / 2) / f, 1.0])
        body = np.array([ray[2], ray[1], -ray[0]])  # yaw +90: view z -> B x (right), view x -> B -z
        u, v = grid.pixels(body / np.linalg.norm(body))
        expected = erp[int(np.clip(round(v), 0, grid.height - 1)), int(round(u)) % grid.width]
        # bilinear sample vs nearest ERP pixel: compare against the 2x2 neighbourhood range
        u0, v0 = int(np.floor(u)), int(np.clip(np.floor(v), 0, grid.height - 2))
        patch = erp[v0:v0 + 2, [u0 % grid.width, (u0 + 1) % grid.width]].reshape(-1, 3).astype(int)
        assert np.all(view[y, x] >= patch.min(axis=0) - 1) and np.all(view[y, x] <= patch.max(axis=0) + 1), \
            (x, y, view[y, x], expected)
    # the optical axis of view 1 is +x of B (right): column 3W/4
    assert sampler.views[1].R_body_view @ np.array([0, 0, 1.0]) == pytest.approx([1, 0, 0], abs=1e-12)


def test_backward_view_wraps_the_seam_of_the_erp():
    grid = ErpGrid(400, 200)
    erp = np.zeros((*grid.shape, 3), np.uint8)
    erp[:, :200] = 50    # left half (theta < 0)
    erp[:, 200:] = 200   # right half
    view = SectorSampler(grid, count=2, fov_deg=60, size=(41, 21)).render_one(erp, 1)  # yaw 180
    # looking backward: the ERP's u = 0 / W seam is in the view centre, no black band
    assert view.min() >= 50
    # facing backward, the view's left (x < centre) is B's right: theta just below +pi, u just below W
    assert view[10, 5, 0] == 200 and view[10, 35, 0] == 50


def test_rows_outside_a_reduced_vertical_span_are_black():
    grid = ErpGrid(360, 90, vertical_span=np.radians(90))
    erp = np.full((*grid.shape, 3), 255, np.uint8)
    view = SectorSampler(grid, count=1, fov_deg=150, size=(60, 60)).render_one(erp, 0)
    assert view[0, 30].max() == 0 and view[30, 30].min() == 255


def test_bad_arguments():
    with pytest.raises(ValueError):
        SectorSampler(ErpGrid(64, 32), count=0)
    with pytest.raises(ValueError):
        SectorSampler(ErpGrid(64, 32), fov_deg=180)
    with pytest.raises(ValueError, match='sampler built'):
        SectorSampler(ErpGrid(64, 32), size=(8, 8)).render_one(np.zeros((10, 10, 3), np.uint8), 0)
