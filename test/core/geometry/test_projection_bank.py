
import cv2
import numpy as np
import pytest
from support.paths import CALIB

from openpano_ros.core.formation.render.feather import FixedFeather, quantize_weights
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import BORDER_RAMP_FRACTION, RADIUS_BANK_M, ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain

DOC_RIGS = CALIB.parents[1] / 'docs' / 'rigs'


def float_maps(layer):
    mapx, mapy = cv2.convertMaps(layer.map1, layer.map2, cv2.CV_32FC1)
    return mapx, mapy


def test_layers_project_the_radius_sphere(quarter_rig, quarter_bank):
    grid = quarter_bank.grid
    rays = grid.rays()
    for radius in RADIUS_BANK_M:
        for index, camera in enumerate(quarter_rig.cameras):
            layer = quarter_bank.layer(index, radius)
            mapx, mapy = float_maps(layer)
            points = rays[layer.valid] * radius
            cam_points = points @ camera.T_cam_body[:3, :3].T + camera.T_cam_body[:3, 3]
            uv, ok = camera.model.project(cam_points)
            assert ok.all()
            # fixed-point maps carry 1/32 pixel
            assert np.abs(uv[:, 0] - mapx[layer.valid]).max() < 1 / 32 + 1e-3
            assert np.abs(uv[:, 1] - mapy[layer.valid]).max() < 1 / 32 + 1e-3
            assert (layer.weight[~layer.valid] == 0).all() and (layer.weight[layer.valid] >= 0).all()


def test_coverage_of_the_default_rig(quarter_bank):
    coverage = quarter_bank.coverage()
    shares = [(coverage == k).mean() for k in range(5)]
    # four 200-degree fisheyes at 90-degree steps: every direction seen at least twice
    assert shares[0] == 0 and shares[1] == 0
    assert shares[2] + shares[3] + shares[4] == pytest.approx(1)
    assert np.allclose([o.centre_column for o in quarter_bank.overlaps], [80, 160, 240, 0])
    assert [(o.left, o.right) for o in quarter_bank.overlaps] == [(3, 0), (0, 1), (1, 2), (2, 3)]


def fixed_point(map1, map2):
    """cv2.remap's CV_16SC2 maps as integer positions in 1/32 px, (H, W, 2)."""
    fraction = np.stack([map2 & 31, map2 >> 5], axis=-1).astype(np.int32)
    return map1.astype(np.int32) * 32 + fraction


def reference_layer(camera, grid, radius):
    """The layer by its definition: every ERP ray projected at once, weights from the angle off the
    optical axis and the distance to the image border, invalid pixels mapped to (-10, -10)."""
    points = grid.rays().reshape(-1, 3) * radius @ camera.T_cam_body[:3, :3].T + camera.T_cam_body[:3, 3]
    uv, valid = camera.model.project(points)
    valid &= camera.model.in_image(uv)
    angle = np.arccos(np.clip(points[:, 2] / np.linalg.norm(points, axis=1), -1, 1))
    u, v = uv[:, 0], uv[:, 1]
    border = np.minimum(np.minimum(u, camera.width - 1 - u), np.minimum(v, camera.height - 1 - v)) + 0.5
    weight = (np.clip(1 - angle / np.radians(camera.model.fov_deg / 2), 0, 1)
              * np.clip(border / (BORDER_RAMP_FRACTION * min(camera.width, camera.height)), 0, 1))
    valid = valid.reshape(grid.shape)
    weight = np.where(valid, weight.reshape(grid.shape), 0).astype(np.float32)
    mapx, mapy = (np.where(valid, c.reshape(grid.shape), -10).astype(np.float32) for c in (u, v))
    return valid, weight, cv2.convertMaps(mapx, mapy, cv2.CV_16SC2)


@pytest.mark.parametrize('rig_file', ['omni_radtan_1280x720.yaml', 'ds_960x960.yaml'])
def test_chunked_culled_build_matches_the_reference_construction(rig_file):
    # the bank projects row blocks, only the rays inside each field of view, on several threads;
    # on this machine it is bit-identical to the reference; allowed: one 1/32 px step of a map on
    # 0.01 % of the pixels, 1e-6 of weight, 0.001 % of the validity (last-bit rounding elsewhere)
    rig = load_camchain(DOC_RIGS / rig_file)
    grid = ErpGrid(400, 200)
    bank = ProjectionBank(rig, grid, radii=(2.0, 30.0))
    for (index, radius), layer in bank._layers.items():
        valid, weight, (map1, map2) = reference_layer(rig.cameras[index], grid, radius)
        assert 0.3 < valid.mean() < 0.9
        assert (layer.valid != valid).mean() <= 1e-5
        both = layer.valid & valid
        assert np.abs(layer.weight - weight)[both].max() <= 1e-6
        steps = np.abs(fixed_point(layer.map1, layer.map2) - fixed_point(map1, map2)).max(axis=-1)[both]
        assert steps.max() <= 1 and (steps > 0).mean() <= 1e-4


def test_upside_down_and_mask(quarter_rig):
    from dataclasses import replace
    flipped_cam = replace(quarter_rig.cameras[1], upside_down=True)
    mask = np.ones((quarter_rig.cameras[2].height, quarter_rig.cameras[2].width), bool)
    mask[: mask.shape[0] // 2] = False
    masked_cam = replace(quarter_rig.cameras[2], mask=mask)
    changed = replace(quarter_rig, cameras=(quarter_rig.cameras[0], flipped_cam, masked_cam, quarter_rig.cameras[3]),
                      fingerprint=quarter_rig.fingerprint + 'x')
    grid = ErpGrid(320, 160)
    plain, other = ProjectionBank(quarter_rig, grid, radii=(30.0,)), ProjectionBank(changed, grid, radii=(30.0,))
    px, py = float_maps(plain.base(1))
    fx, fy = float_maps(other.base(1))
    valid = plain.base(1).valid
    assert np.allclose(fx[valid], quarter_rig.cameras[1].width - 1 - px[valid], atol=0.07)
    assert np.allclose(fy[valid], quarter_rig.cameras[1].height - 1 - py[valid], atol=0.07)
    _, my = float_maps(plain.base(2))
    upper = plain.base(2).valid & (my < mask.shape[0] // 2 - 2)
    assert upper.any() and not other.base(2).valid[upper].any()


def test_disk_cache_round_trip(quarter_rig, tmp_path):
    grid = ErpGrid(160, 80)
    first = ProjectionBank(quarter_rig, grid, radii=(4.0, 30.0), cache_dir=tmp_path)
    files = sorted(tmp_path.glob('bank_*.npz'))
    assert len(files) == 7  # cam0 sits at the origin: one table serves both radii
    again = ProjectionBank(quarter_rig, grid, radii=(4.0, 30.0), cache_dir=tmp_path)
    for key, layer in first._layers.items():
        assert np.array_equal(layer.map1, again._layers[key].map1)
        assert np.array_equal(layer.weight, again._layers[key].weight)


def test_feather_weights_sum_to_one_and_constant_image_is_kept(quarter_bank):
    feather = FixedFeather(quarter_bank)
    covered = quarter_bank.coverage() > 0
    assert np.allclose(np.sum(feather.weights, axis=0)[covered], 1, atol=1e-6)
    assert (np.sum(quantize_weights(feather.weights), axis=0, dtype=np.int32)[covered] == 255).all()
    images = [np.full((c.height, c.width, 3), (40, 120, 200), np.uint8) for c in quarter_bank.rig.cameras]
    erp = feather.render(images)
    assert np.abs(erp[covered].astype(int) - (40, 120, 200)).max() <= 1
    with pytest.raises(ValueError, match='expected 4 images, got 3'):
        feather.render(images[:3])


@pytest.mark.parametrize('radius', [2.0, 12.0])
def test_layer_of_the_sphere_radius_reproduces_the_true_erp(quarter_rig, radius):
    from openpano_ros.sim import SceneConfig, SyntheticScene, render_true_erp, render_views
    grid = ErpGrid(320, 160)
    bank = ProjectionBank(quarter_rig, grid, radii=(radius, 30.0))
    scene = SyntheticScene(SceneConfig(kind='sphere', sphere_radius=radius))
    views = render_views(quarter_rig, scene)
    truth, depth = render_true_erp(scene, None, grid)
    assert np.allclose(depth, radius, rtol=1e-5)
    for index, view in enumerate(views):
        layer = bank.layer(index, radius)
        warped = layer.warp(view).astype(np.float64)
        mse = ((warped - truth)[layer.valid] ** 2).mean()
        psnr = 10 * np.log10(255 ** 2 / mse)
        assert psnr >= 35.0, (index, psnr)
        # and the wrong radius does not (cameras off the body origin see parallax)
        if index:
            wrong = bank.layer(index, 30.0)
            mse_wrong = ((wrong.warp(view).astype(np.float64) - truth)[wrong.valid] ** 2).mean()
            assert mse_wrong > 2 * mse
