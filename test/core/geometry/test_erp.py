import numpy as np
import pytest

from openpano_ros.core.geometry.erp import ErpGrid, angles_to_rays, wrapped_column_delta, wrapped_pixel_distance


def test_known_directions_land_on_their_pixels():
    grid = ErpGrid(1280, 640)
    cases = {  # direction in B (x right, y down, z forward) -> (u, v)
        (0, 0, 1): (640, 319.5),      # forward: centre column, horizon
        (1, 0, 0): (960, 319.5),      # right
        (-1, 0, 0): (320, 319.5),     # left
        (0, -1, 0): (None, 0.0),      # up: top row
        (0, 1, 0): (None, 639.0),     # down: bottom row
    }
    for ray, (u, v) in cases.items():
        got = grid.pixels(np.array(ray, float))
        assert got[1] == pytest.approx(v)
        if u is not None:
            assert got[0] == pytest.approx(u)
    theta, phi = np.radians(37.0), np.radians(-21.0)
    u, v = grid.pixels(angles_to_rays(theta, phi))
    assert u == pytest.approx((theta + np.pi) / (2 * np.pi) * 1280)
    assert v == pytest.approx((phi / np.pi + 0.5) * 639)


def test_rays_round_trip_and_wrap():
    grid = ErpGrid(320, 160)
    rays = grid.rays()
    u, v = np.meshgrid(np.arange(320), np.arange(160))
    assert np.allclose(np.linalg.norm(rays, axis=-1), 1)
    pix = grid.pixels(rays)
    interior = (v > 0) & (v < 159)  # longitude is undefined at the poles
    assert np.allclose(pix[..., 0][interior], u[interior], atol=1e-6)
    assert np.allclose(pix[..., 1], v, atol=1e-6)
    # continuity across theta = +-pi: column 0 (theta = -pi) and column W (theta = +pi) coincide
    theta_0, _ = grid.angles(0, 80)
    theta_w, _ = grid.angles(320, 80)
    assert np.allclose(angles_to_rays(theta_0, 0.3), angles_to_rays(theta_w, 0.3))
    neighbours = angles_to_rays(*grid.angles(np.array([319.0, 320.0]), np.array([80, 80])))
    step = np.degrees(np.arccos(np.clip(neighbours[0] @ neighbours[1], -1, 1)))
    assert step == pytest.approx(360 / 320, rel=1e-3)  # one column, at row 80 (just off the horizon)


def test_wrapped_distances():
    assert wrapped_column_delta(1, 1279, 1280) == pytest.approx(2)
    assert wrapped_column_delta(1279, 1, 1280) == pytest.approx(-2)
    d = wrapped_pixel_distance(np.array([[0.5, 10.0]]), np.array([[1279.5, 13.0]]), 1280)
    assert d[0] == pytest.approx(np.hypot(1, 3))


def test_invalid_grids_are_rejected():
    with pytest.raises(ValueError, match='vertical_span'):
        ErpGrid(100, 50, 4.0)
    with pytest.raises(ValueError, match='at least 2x2'):
        ErpGrid(1, 50)
