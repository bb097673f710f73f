"""Gated local mesh against known displacement fields."""
import cv2
import numpy as np
import pytest

from openpano_ros.core.formation.estimate.local_mesh import MeshParams, apply_flow, fit_local_mesh, keep_mesh
from openpano_ros.core.geometry.erp import band_columns

W, H = 1280, 640


def smooth_field(local_x, y):
    """~12 px misalignment varying smoothly over the band (ERP pixels)."""
    return np.stack([9.0 + 3.0 * np.sin(y / 90.0), 7.0 + 2.0 * np.cos(local_x / 40.0 + y / 150.0)], axis=-1)


def controls(band, n, rng, displacement):
    local_x = rng.uniform(0, len(band) - 1, n)
    y = rng.uniform(80, H - 80, n)
    pos_left = np.stack([np.mod(band[0] + local_x, W), y], axis=1)
    pos_right = pos_left + displacement(local_x, y)
    pos_right[:, 0] = np.mod(pos_right[:, 0], W)
    return pos_left, pos_right


@pytest.mark.parametrize('centre', [320.0, 0.0])  # 0: band straddles the ERP wrap
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_accepts_a_fixable_smooth_misalignment(centre, seed):
    rng = np.random.default_rng(seed)
    band = band_columns(centre, 72, W)
    pos_l, pos_r = controls(band, 60, rng, lambda x, y: smooth_field(x, y) + rng.normal(0, 0.3, (len(x), 2)))
    result = fit_local_mesh(pos_l, pos_r, band, H, W)
    assert result.triggered and result.accepted, result.reason
    s = result.stats
    assert (s['n_fit'], s['n_val']) == (40, 20)
    assert 9.0 < s['before_median'] < 14.0
    assert s['after_median'] < 0.15 * s['before_median']
    assert s['after_p90'] < s['before_p90']
    assert result.flow.shape == (H, len(band), 2) and result.flow.dtype == np.float32
    # the dense flow reproduces the field where controls are (rows 80..560)
    ys, xs = np.mgrid[100:540:20, 0:len(band):8]
    err = np.hypot(*(result.flow[ys, xs] - smooth_field(xs.astype(float), ys.astype(float))).transpose(2, 0, 1))
    assert np.median(err) < 1.0


def test_rejects_unstructured_noise():
    band = band_columns(320.0, 72, W)
    accepted = []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)

        def noise(x, y, rng=rng):
            angle = rng.uniform(0, 2 * np.pi, len(x))
            size = rng.uniform(9.0, 15.0, len(x))
            return np.stack([size * np.cos(angle), size * np.sin(angle)], axis=1)

        result = fit_local_mesh(*controls(band, 60, rng, noise), band, H, W)
        assert result.triggered and result.stats['median_px'] > 8.0
        assert result.flow is None
        accepted.append(result.accepted)
    assert not any(accepted)


def test_not_triggered_below_the_gate():
    band = band_columns(320.0, 72, W)
    rng = np.random.default_rng(4)
    few = fit_local_mesh(*controls(band, 14, rng, smooth_field), band, H, W)
    assert not few.triggered and not few.accepted and few.flow is None
    small = fit_local_mesh(*controls(band, 60, rng, lambda x, y: 0.6 * smooth_field(x, y)), band, H, W)
    assert small.stats['median_px'] <= 8.0
    assert not small.triggered and not small.accepted
    # controls outside the band do not count
    pos_l, pos_r = controls(band_columns(640.0, 72, W), 60, rng, smooth_field)
    outside = fit_local_mesh(pos_l, pos_r, band, H, W)
    assert outside.stats['n_controls'] == 0 and not outside.triggered
    # the gate scales with the ERP width: 6 px at 640 columns is 12 px at 1280
    half = band_columns(160.0, 36, 640)
    pos_l, pos_r = controls(half, 60, rng, lambda x, y: np.full((len(x), 2), 5.0))
    assert fit_local_mesh(np.mod(pos_l, 640), np.mod(pos_r, 640), half, 320, 640).triggered


def test_acceptance_rule_thresholds():
    band = band_columns(320.0, 72, W)
    rng = np.random.default_rng(7)
    pos_l, pos_r = controls(band, 60, rng, smooth_field)
    strict = MeshParams(min_gain_frac=0.99)  # impossible relative gain
    assert not fit_local_mesh(pos_l, pos_r, band, H, W, strict).accepted
    assert fit_local_mesh(pos_l, pos_r, band, H, W).accepted


def test_apply_flow_moves_right_content_onto_left_positions():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.uniform(0, 255, (H, W, 3)).astype(np.float32), (0, 0), 2.0)
    band = band_columns(0.0, 72, W)  # wraps around column 0
    flow = np.zeros((H, len(band), 2), np.float32)
    flow[..., 0], flow[..., 1] = 5.0, -3.0
    out = apply_flow(image, flow, band)
    expected = np.roll(image, (3, -5), axis=(0, 1))  # out(x, y) = image(x + 5, y - 3)
    rows = slice(3, H)
    np.testing.assert_allclose(out[rows][:, band], expected[rows][:, band], atol=1e-3)
    outside = np.setdiff1d(np.arange(W), band)
    np.testing.assert_array_equal(out[:, outside], image[:, outside])
    mask = np.ones((H, W), bool)
    mask[:, 10] = False
    moved = apply_flow(mask, flow, band, cv2.INTER_NEAREST)
    assert moved.dtype == bool and not moved[:, 5].any() and moved[:, 4].all()
    with pytest.raises(ValueError, match='flow must have shape'):
        apply_flow(image, flow[:, :10], band)


def test_flow_corrects_a_rendered_misalignment():
    """Right layer = left layer displaced by the smooth field; the accepted flow undoes it."""
    rng = np.random.default_rng(3)
    band = band_columns(320.0, 72, W)
    left = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 3.0)
    gx, gy = np.meshgrid(np.arange(len(band), dtype=float), np.arange(H, dtype=float))
    true = smooth_field(gx, gy)
    # right(p_L + d(p_L)) = left(p_L): build right by inverse sampling, approximately
    right = left.copy()
    inv_x = np.mod(band[None, :] - true[..., 0], W).astype(np.float32)
    inv_y = np.clip(gy - true[..., 1], 0, H - 1).astype(np.float32)
    right[:, band] = cv2.remap(left, inv_x, inv_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    result = fit_local_mesh(*controls(band, 80, rng, smooth_field), band, H, W)
    assert result.accepted
    corrected = apply_flow(right, result.flow, band)
    core = (slice(120, 520), slice(24, len(band) - 24))
    before = np.abs(right[:, band] - left[:, band])[core].mean()
    after = np.abs(corrected[:, band] - left[:, band])[core].mean()
    assert after < 0.35 * before


def test_keep_mesh_tolerance():
    assert keep_mesh(0.105, 0.100)
    assert not keep_mesh(0.1051, 0.100)
    assert keep_mesh(0.09, 0.10)
