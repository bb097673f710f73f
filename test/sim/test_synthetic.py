"""Synthetic field rig: determinism, ground-truth geometry, photometric switches, cache, reprojection."""
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from support.paths import CALIB

from openpano_ros import sim as syn
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.rig import body_rotation, load_camchain
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.sim import cache as sim_cache

GRID = ErpGrid(320, 160)
DISTANCES = (2.0, 5.0, 10.0, 20.0)


@pytest.fixture(scope='module')
def near_scene():
    return syn.SyntheticScene(syn.SceneConfig(kind='near', obstacle_distances=DISTANCES))


@pytest.fixture(scope='module')
def near_views(quarter_rig, near_scene):
    return syn.render_views(quarter_rig, near_scene)


def pixel_rays(cam):
    """Unit rays (H, W, 3) of the pixel centres in the camera frame and their validity."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    return cam.model.unproject(np.stack([u, v], axis=-1))


def overlap_column(azimuth_deg, grid=GRID):
    return int(round(grid.column_of(np.radians(azimuth_deg)))) % grid.width


def psnr(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(float) - b.astype(float)) ** 2))


def reprojection_psnr(rig, views, erp, depth, grid):
    """Per camera: the ERP rebuilt from the camera image through the true depth vs the true ERP."""
    points = grid.rays() * depth[..., None]  # body frame
    result = []
    for cam, image in zip(rig.cameras, views):
        uv, ok = cam.model.project(points @ cam.T_cam_body[:3, :3].T + cam.T_cam_body[:3, 3])
        inside = cv2.erode(pixel_rays(cam)[1].astype(np.uint8), np.ones((5, 5), np.uint8))
        maps = uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)
        sampled = cv2.remap(image, *maps, cv2.INTER_LINEAR)
        valid = ok & (cv2.remap(inside, *maps, cv2.INTER_NEAREST) > 0)
        assert valid.mean() > 0.4, cam.name
        result.append(psnr(sampled[valid], erp[valid]))
    return result


# ---------------------------------------------------------------- determinism

def test_same_seed_renders_identically_and_another_seed_differs(quarter_rig, near_views):
    again = syn.render_views(quarter_rig,
                             syn.SyntheticScene(syn.SceneConfig(kind='near', obstacle_distances=DISTANCES)))
    other = syn.render_views(quarter_rig, syn.SyntheticScene(syn.SceneConfig(kind='near', seed=1,
                                                                     obstacle_distances=DISTANCES)))
    for a, b, c in zip(near_views, again, other):
        assert a.dtype == np.uint8 and a.shape == (272, 320, 3)
        np.testing.assert_array_equal(a, b)
        assert np.abs(a.astype(int) - c).mean() > 5


def test_views_are_black_outside_the_field_of_view_and_textured_inside(quarter_rig, near_views):
    for cam, image in zip(quarter_rig.cameras, near_views):
        outside = cv2.erode((~pixel_rays(cam)[1]).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert outside.mean() > 0.3 and image[outside].max() == 0
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        assert len(cv2.AKAZE_create().detect(gray)) > 100


def test_trajectory_is_deterministic_smooth_forward_flight():
    poses = syn.trajectory(60, 20.0, seed=3)
    assert np.allclose(poses[0].R_world_body, np.eye(3)) and np.allclose(poses[0].p_world_body, 0)
    again = syn.trajectory(60, 20.0, seed=3)
    assert all(np.array_equal(a.p_world_body, b.p_world_body) for a, b in zip(poses, again))
    positions = np.array([p.p_world_body for p in poses])
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) * 20.0
    assert speed.min() >= 2.0 and speed.max() <= 4.0 and np.ptp(speed) < 1e-3
    assert positions[-1, 2] > 5.0 and np.abs(positions[:, 1]).max() == 0
    yaw = np.degrees([np.arctan2(p.R_world_body[0, 2], p.R_world_body[2, 2]) for p in poses])
    assert np.abs(yaw).max() < 12 and np.abs(np.diff(yaw)).max() < 1.0
    assert np.allclose([p.R_world_body @ p.R_world_body.T for p in poses], np.eye(3))


# ---------------------------------------------------------------- ground truth geometry

def test_traced_depth_of_camera_rays_lies_on_the_sphere(quarter_rig):
    radius = 3.0
    scene = syn.SyntheticScene(syn.SceneConfig(kind='sphere', sphere_radius=radius))
    pose = syn.trajectory(30, seed=1)[-1]
    pose = Pose(pose.R_world_body, np.array([0.4, -0.2, 0.7]))
    rng = np.random.default_rng(0)
    origins, directions = [], []
    for cam in quarter_rig.cameras:
        rays, valid = pixel_rays(cam)
        rays = rays[valid][rng.choice(valid.sum(), 500, replace=False)]
        directions.append(rays @ cam.T_cam_body[:3, :3] @ pose.R_world_body.T)
        origins.append(np.tile(pose.R_world_body @ cam.center_body + pose.p_world_body, (500, 1)))
    origins, directions = np.concatenate(origins), np.concatenate(directions)
    rgb, depth = scene.trace(origins, directions)
    hit = origins + depth[:, None].astype(float) * directions
    np.testing.assert_allclose(np.linalg.norm(hit, axis=1), radius, rtol=1e-6)
    assert rgb.dtype == np.float32 and rgb.shape == (2000, 3) and rgb.min() >= 0 and rgb.max() <= 1


def test_ground_and_sky_depths_are_analytic():
    scene = syn.SyntheticScene(syn.SceneConfig(kind='far'))
    rng = np.random.default_rng(1)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    _, depth = scene.trace(np.zeros(3), d)
    down = d[:, 1] > 0
    ground = scene.config.ground_depth / d[down, 1]
    assert np.all(depth[down] <= ground * (1 + 1e-6))
    on_ground = np.isclose(depth[down], ground, rtol=1e-6)
    assert on_ground.mean() > 0.8
    assert np.all(depth[down][~on_ground] >= 12.0)  # far: everything but the ground is >= 12 m
    up = depth[~down]
    assert np.all(up[np.isfinite(up)] >= 12.0) and np.isinf(up).mean() > 0.5  # sky


def test_true_erp_depth_on_the_sphere_is_the_radius():
    scene = syn.SyntheticScene(syn.SceneConfig(kind='sphere', sphere_radius=2.5))
    erp, depth = syn.render_true_erp(scene, None, GRID)
    assert erp.shape == (160, 320, 3) and erp.dtype == np.uint8 and depth.dtype == np.float32
    np.testing.assert_allclose(depth, 2.5, rtol=1e-6)


@pytest.mark.parametrize('frame', [0, 40])
def test_near_obstacles_sit_at_the_configured_distance_in_each_overlap(near_scene, frame):
    """The obstacles ride with the rig: the distance holds on a moved pose too."""
    pose = syn.trajectory(frame + 1, seed=0)[frame]
    _, depth = syn.render_true_erp(near_scene, pose, GRID)
    horizon = [GRID.height // 2 - 1, GRID.height // 2]
    for azimuth, distance in zip(syn.OVERLAP_AZIMUTHS_DEG, DISTANCES):
        u = overlap_column(azimuth)
        np.testing.assert_allclose(depth[horizon, u], distance, rtol=0.01)
        # the obstacle fills the +-10 degree (+-72 px of 1280) overlap band at the horizon
        band = depth[np.ix_(horizon, (u + np.arange(-8, 9)) % GRID.width)]
        assert band.max() < distance * 1.05


def test_single_obstacle_distance_applies_to_all_overlaps():
    scene = syn.SyntheticScene(syn.SceneConfig(kind='near', obstacle_distances=6.0))
    assert scene.config.obstacle_distances == (6.0,) * 4
    _, depth = syn.render_true_erp(scene, None, GRID)
    for azimuth in syn.OVERLAP_AZIMUTHS_DEG:
        np.testing.assert_allclose(depth[80, overlap_column(azimuth)], 6.0, rtol=0.01)


def test_config_rejects_unknown_kind_and_bad_distances():
    with pytest.raises(ValueError, match='kind'):
        syn.SceneConfig(kind='forest')
    with pytest.raises(ValueError, match='obstacle_distances'):
        syn.SceneConfig(obstacle_distances=(1.0, 2.0))


# ---------------------------------------------------------------- reprojection (the key test)

@pytest.mark.parametrize('moved', [False, True])
def test_sphere_views_reproject_onto_the_true_erp(quarter_rig, moved):
    """Camera pixels sampled at the projection of each ERP pixel's 3D point match the true ERP.

    The project needs >= 35 dB; this texture gives ~52 dB, and 45 dB also guards the sub-pixel
    conventions (a quarter-pixel offset of the sub-samples drops it to ~42 dB).
    """
    scene = syn.SyntheticScene(syn.SceneConfig(kind='sphere', sphere_radius=3.0))
    pose = Pose(body_rotation(10, 20, 70), np.array([0.5, 0.3, -0.8])) if moved else None
    views = syn.render_views(quarter_rig, scene, pose)
    erp, depth = syn.render_true_erp(scene, pose, GRID)
    if not moved:
        np.testing.assert_allclose(depth, 3.0, rtol=1e-6)
    for value in reprojection_psnr(quarter_rig, views, erp, depth, GRID):
        assert value >= 45.0


def test_far_views_reproject_onto_the_true_erp(quarter_rig):
    """Same on the far scene through the true depth (parallax-free up to occlusion edges)."""
    scene = syn.SyntheticScene(syn.SceneConfig(kind='far'))
    erp, depth = syn.render_true_erp(scene, None, GRID)
    depth = np.where(np.isfinite(depth), depth, 1e4)
    for value in reprojection_psnr(quarter_rig, syn.render_views(quarter_rig, scene), erp, depth, GRID):
        assert value >= 32.0


def test_true_erp_follows_the_pose_yaw():
    """A yaw of exactly k columns shifts the true ERP by k columns."""
    scene = syn.SyntheticScene(syn.SceneConfig(kind='far'))
    k = 20
    yaw = 2 * np.pi * k / GRID.width
    c, s = np.cos(yaw), np.sin(yaw)
    pose = Pose(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.zeros(3))
    erp, depth = syn.render_true_erp(scene, None, GRID)
    turned, turned_depth = syn.render_true_erp(scene, pose, GRID)
    assert np.abs(turned.astype(int) - np.roll(erp, -k, axis=1)).max() <= 1
    np.testing.assert_allclose(turned_depth, np.roll(depth, -k, axis=1), rtol=1e-5)


# ---------------------------------------------------------------- photometric

def test_gains_scale_the_mean_intensity(quarter_rig, near_scene, near_views):
    gains = (0.8, 1.1, (0.9, 1.0, 0.7), 1.0)
    lit = syn.render_views(quarter_rig, near_scene, photometric=syn.Photometric(gains=gains))
    for cam, plain, gained, gain in zip(quarter_rig.cameras, near_views, lit, gains):
        valid = pixel_rays(cam)[1]
        ratio = gained[valid].reshape(-1, 3).mean(0) / plain[valid].reshape(-1, 3).mean(0)
        np.testing.assert_allclose(ratio, np.broadcast_to(gain, 3), rtol=0.01)


def test_vignetting_darkens_the_periphery_as_specified(quarter_rig, near_scene, near_views):
    strength = 0.4
    dark = syn.render_views(quarter_rig, near_scene, photometric=syn.Photometric(vignetting=strength))
    for cam, plain, vignetted in zip(quarter_rig.cameras, near_views, dark):
        rays, valid = pixel_rays(cam)
        theta = np.degrees(np.arccos(np.clip(rays[..., 2], -1, 1)))
        for lo, hi in ((0, 15), (60, 70), (85, 95)):
            ring = valid & (theta >= lo) & (theta < hi)
            ratio = vignetted[ring].astype(float).sum() / plain[ring].astype(float).sum()
            expected = 1 - strength * (np.radians((lo + hi) / 2) / np.radians(100)) ** 2
            assert ratio == pytest.approx(expected, abs=0.02), (cam.name, lo)


def test_noise_has_the_requested_sigma_and_is_seeded_per_frame(quarter_rig, near_scene, near_views):
    noisy, one = syn.Photometric(noise_sigma=3.0), replace(quarter_rig, cameras=quarter_rig.cameras[:1])
    first = syn.render_views(one, near_scene, photometric=noisy, frame=5)
    again = syn.render_views(one, near_scene, photometric=noisy, frame=5)
    other = syn.render_views(one, near_scene, photometric=noisy, frame=6)
    valid = pixel_rays(quarter_rig.cameras[0])[1]
    diff = first[0][valid].astype(float) - near_views[0][valid]
    assert diff.std() == pytest.approx(3.0, rel=0.05) and abs(diff.mean()) < 0.1
    np.testing.assert_array_equal(first[0], again[0])
    assert not np.array_equal(first[0], other[0])


def test_upside_down_camera_and_mask(quarter_rig, near_scene, near_views):
    cam = quarter_rig.cameras[1]
    mask = np.ones((cam.height, cam.width), bool)
    mask[:, : cam.width // 3] = False
    cameras = quarter_rig.cameras
    turned = replace(quarter_rig, cameras=(cameras[0], replace(cam, upside_down=True, mask=mask), *cameras[2:]))
    views = syn.render_views(turned, near_scene)
    expected = near_views[1].copy()
    expected[~mask] = 0
    np.testing.assert_array_equal(views[1], expected[::-1, ::-1])
    np.testing.assert_array_equal(views[0], near_views[0])


# ---------------------------------------------------------------- cached sequences

def test_sequence_is_cached_and_reused(quarter_rig, tmp_path, monkeypatch):
    config = syn.SceneConfig(kind='near', obstacle_distances=DISTANCES)
    groups = syn.load_or_render_sequence(quarter_rig, config, 2, grid=GRID, cache_dir=tmp_path)
    assert [g.index for g in groups] == [0, 1] and groups[0].stamp_ns == syn.STAMP0_NS
    assert groups[1].stamp_ns - groups[0].stamp_ns == 50_000_000  # 20 Hz
    poses = syn.trajectory(2, seed=config.seed)
    assert all(np.array_equal(g.pose.p_world_body, p.p_world_body) for g, p in zip(groups, poses))
    np.testing.assert_allclose(groups[0].depth[80, overlap_column(0)], 2.0, rtol=0.01)
    rendered = syn.render_views(quarter_rig, syn.SyntheticScene(config), poses[1], frame=1)
    np.testing.assert_array_equal(groups[1].images[2], rendered[2])

    def fail(*args, **kwargs):
        raise AssertionError('rendered instead of loading the cache')

    monkeypatch.setattr(sim_cache, 'render_views', fail)
    monkeypatch.setattr(sim_cache, 'render_true_erp', fail)
    loaded = syn.load_or_render_sequence(quarter_rig, config, 2, grid=GRID, cache_dir=tmp_path)
    for a, b in zip(groups, loaded):
        assert a.stamp_ns == b.stamp_ns
        np.testing.assert_array_equal(a.erp, b.erp)
        np.testing.assert_array_equal(a.depth, b.depth)
        for x, y in zip(a.images, b.images):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(AssertionError, match='rendered'):
        syn.load_or_render_sequence(quarter_rig, replace(config, seed=1), 1, grid=GRID, cache_dir=tmp_path)
    assert not list(tmp_path.rglob('*.tmp*'))


def test_sphere_sequence_only_turns_so_the_depth_stays_the_radius(quarter_rig, tmp_path):
    config = syn.SceneConfig(kind='sphere', sphere_radius=2.0)
    groups = syn.load_or_render_sequence(quarter_rig, config, 2, grid=GRID, cache_dir=tmp_path)
    assert np.abs(groups[1].pose.R_world_body - np.eye(3)).max() > 1e-4
    for group in groups:
        assert np.array_equal(group.pose.p_world_body, np.zeros(3))
        np.testing.assert_allclose(group.depth, 2.0, rtol=1e-6)


def test_cache_key_depends_on_what_is_rendered(quarter_rig):
    config, grid = syn.SceneConfig(), GRID
    key = syn.sequence_key(quarter_rig, config, syn.Photometric(), grid)
    assert key == syn.sequence_key(quarter_rig, syn.SceneConfig(), syn.Photometric(), ErpGrid(320, 160))
    others = [syn.sequence_key(quarter_rig, replace(config, seed=1), syn.Photometric(), grid),
              syn.sequence_key(quarter_rig, replace(config, kind='far'), syn.Photometric(), grid),
              syn.sequence_key(quarter_rig, replace(config, obstacle_distances=4.0), syn.Photometric(), grid),
              syn.sequence_key(quarter_rig, config, syn.Photometric(vignetting=0.3), grid),
              syn.sequence_key(quarter_rig, config, syn.Photometric(), ErpGrid(640, 320)),
              syn.sequence_key(quarter_rig, config, syn.Photometric(), None),
              syn.sequence_key(load_camchain(CALIB).scaled(0.5), config, syn.Photometric(), grid),
              syn.sequence_key(replace(quarter_rig, cameras=(replace(quarter_rig.cameras[0], upside_down=True),
                                                             *quarter_rig.cameras[1:])),
                               config, syn.Photometric(), grid)]
    assert len({key, *others}) == len(others) + 1


def test_unreadable_cached_group_is_rendered_again(quarter_rig, tmp_path, monkeypatch):
    config = syn.SceneConfig(kind='far')
    first = syn.load_or_render_sequence(quarter_rig, config, 2, cache_dir=tmp_path)
    folder = tmp_path / syn.sequence_key(quarter_rig, config, syn.Photometric(), None)
    (folder / '00001_cam3.png').write_bytes(b'not a png')
    calls = []
    render = syn.render_views
    monkeypatch.setattr(sim_cache, 'render_views', lambda *a, **k: calls.append(k['frame']) or render(*a, **k))
    again = syn.load_or_render_sequence(quarter_rig, config, 3, cache_dir=tmp_path)  # also extends the sequence
    assert calls == [1, 2]
    np.testing.assert_array_equal(again[1].images[3], first[1].images[3])
    assert again[0].erp is None and again[0].depth is None


def test_default_cache_dir_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv('OPENPANO_CACHE', str(tmp_path))
    assert syn.default_cache_dir() == tmp_path / 'synthetic'
    monkeypatch.delenv('OPENPANO_CACHE')
    assert syn.default_cache_dir() == Path.home() / '.cache' / 'openpano_ros' / 'synthetic'


# ---------------------------------------------------------------- the existing scenes stay as they were

# sequence key (field photometry, 160x80 grid) of each scene, and 8x8 block sums of the views and true ERP
# and block means of the true depth of group 2 (rig at 1/8 scale; scene_blocks.npz), recorded before the
# scenes of real-image effects were added (sim.scenes). Block sums, not a hash of the bytes: numpy's
# transcendental functions differ in the last bit between its SIMD paths, and an AVX-512 machine renders
# one pixel of these views one grey level off the AVX2 machine the hashes were recorded on.
SCENE_KEYS = {
    'far': '7947b4a3927573eeccb3',
    'near': '6d6be0e811c7fd663c1e',
    'sphere': '8c61efa41f25ef6bbdb6',
    'indoor': 'e718fc16b3ab4f75c41d',
    'low_flight': '3675b469e10e7dc0a15f',
    'poles': '12f389266818a6c4a88a',
    'moving': '328664cb6ad16b349436',
}
SCENE_BLOCKS = Path(__file__).with_name('scene_blocks.npz')


def block_sums(image: np.ndarray) -> np.ndarray:
    """uint16 sums over 8x8 pixel blocks per channel (the image sides are multiples of 8)."""
    h, w = image.shape[:2]
    return image.reshape(h // 8, 8, w // 8, 8, -1).sum(axis=(1, 3), dtype=np.uint16)


def depth_blocks(depth: np.ndarray) -> np.ndarray:
    """float32 means over 8x8 pixel blocks of the depth clipped at 1 km (the sky is infinite)."""
    h, w = depth.shape
    return np.minimum(depth, 1e3).reshape(h // 8, 8, w // 8, 8).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def assert_blocks_match(blocks: np.ndarray, reference: np.ndarray, what: str) -> None:
    """At most 1 % of the blocks differ, none by more than one grey level on average over its 64 pixels."""
    difference = np.abs(blocks.astype(np.int32) - reference.astype(np.int32))
    assert difference.max() <= 64 and np.mean(difference > 0) <= 0.01, (what, difference.max(), np.mean(difference > 0))


@pytest.mark.parametrize('kind', list(SCENE_KEYS))
def test_existing_scenes_keep_their_cache_keys_and_render_as_they_did(kind):
    from openpano_ros.sim import scenes

    rig, grid = load_camchain(CALIB).scaled(0.125), ErpGrid(160, 80)
    config = scenes.scene_config(kind)
    pose = syn.trajectory(3, 20.0, 0, **syn.scene_motion(kind))[2]
    at_trigger = syn.camera_pose(2, 0.0, 20.0, 0, **syn.scene_motion(kind))  # a camera triggered on time
    assert np.array_equal(at_trigger.R_world_body, pose.R_world_body)
    assert np.array_equal(at_trigger.p_world_body, pose.p_world_body)
    assert syn.sequence_key(rig, config, syn.FIELD_PHOTOMETRIC, grid) == SCENE_KEYS[kind]
    reference = np.load(SCENE_BLOCKS)
    scene = syn.SyntheticScene(config)
    for i, image in enumerate(syn.render_views(rig, scene, pose, syn.FIELD_PHOTOMETRIC, frame=2)):
        assert_blocks_match(block_sums(image), reference[f'{kind}/view{i}'], f'view {i}')
    erp, depth = syn.render_true_erp(scene, pose, grid)
    assert_blocks_match(block_sums(erp), reference[f'{kind}/erp'], 'true ERP')
    np.testing.assert_allclose(depth_blocks(depth), reference[f'{kind}/depth'], rtol=1e-4)
