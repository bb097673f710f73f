"""The synthetic scenes of what real images have (sim.scenes): a specular floor, untextured walls,
people moving while the cameras are triggered at different times, per-camera exposure and white
balance, and the rig's body in view; each one's true depth and ERP against its rendered views."""
import copy

import cv2
import numpy as np
import pytest
from support.paths import CALIB

from openpano_ros import sim as syn
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.sim import scenes

GRID = ErpGrid(320, 160)


@pytest.fixture(scope='module')
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp('scenes')


def sequence(rig, cache, kind, n=3, **config):
    return syn.load_or_render_sequence(rig, scenes.scene_config(kind, **config), n, grid=GRID, cache_dir=cache)


def reproject(cam, image, depth):
    """The camera image sampled at each ERP pixel's true point (body frame), and where that is valid."""
    points = GRID.rays() * np.where(np.isfinite(depth), depth, 1e4)[..., None]
    uv, ok = cam.model.project(points @ cam.T_cam_body[:3, :3].T + cam.T_cam_body[:3, 3])
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    inside = cv2.erode(cam.model.unproject(np.stack([u, v], axis=-1))[1].astype(np.uint8), np.ones((5, 5), np.uint8))
    maps = uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)
    return cv2.remap(image, *maps, cv2.INTER_LINEAR), ok & (cv2.remap(inside, *maps, cv2.INTER_NEAREST) > 0)


def psnr(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(float) - b.astype(float)) ** 2))


def test_new_kinds_are_offered_with_their_motions():
    for kind in ('specular', 'blank_walls', 'walkers', 'exposure', 'rig_body'):
        assert kind in syn.SCENE_KINDS and kind in syn.CLOSE_SCENE_KINDS and kind in scenes.MOTIONS
    assert syn.SceneConfig(kind='walkers').trigger_offsets_s == syn.WALKERS_TRIGGER_OFFSETS_S
    gaps = np.abs(np.diff(syn.WALKERS_TRIGGER_OFFSETS_S + syn.WALKERS_TRIGGER_OFFSETS_S[:1]))
    assert gaps.min() >= 0.005 and gaps.max() <= 0.020  # neighbouring cameras 5-20 ms apart
    assert syn.SceneConfig(kind='moving').trigger_offsets_s == ()
    full = load_camchain(CALIB)
    keys = {syn.sequence_key(full, syn.SceneConfig(kind='moving', trigger_offsets_s=offsets), syn.Photometric(), GRID)
            for offsets in ((), (0.0, 0.02), None)}
    assert len(keys) == 2  # None is the kind's (none for `moving`); offsets are part of the key


# ---------------------------------------------------------------- specular floor

def test_specular_floor_mirrors_the_room_and_its_true_depth_is_the_floor(quarter_rig):
    scene = syn.SyntheticScene(scenes.scene_config('specular'))
    erp, depth = syn.render_true_erp(scene, None, GRID)
    rays = GRID.rays()
    down = rays[..., 1] > 0.6  # steeply down: the floor only
    floor_depth = (scenes.LOBBY_HI[1] - 1e-3) / np.maximum(rays[..., 1], 1e-9)
    np.testing.assert_allclose(depth[down], floor_depth[down], rtol=1e-5)
    floor = (rays[..., 1] > 0.05) & np.isclose(depth, floor_depth, rtol=1e-5)
    floor = cv2.erode(floor.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert floor.mean() > 0.2

    matte_scene = copy.copy(scene)  # the same scene with a matte floor
    object.__setattr__(matte_scene, 'primitives', tuple(copy.copy(p) for p in scene.primitives))
    for p in matte_scene.primitives:
        p.reflective = False
    matte, matte_depth = syn.render_true_erp(matte_scene, None, GRID)
    assert np.array_equal(depth, matte_depth)
    assert np.array_equal(erp[~floor & (rays[..., 1] < 0)], matte[~floor & (rays[..., 1] < 0)])  # walls, ceiling
    shown = erp[floor].astype(float) - matte[floor]
    assert np.abs(shown).mean() > 8.0

    # what the floor adds is the room seen along the mirrored ray from the floor point
    points = (rays[floor] * depth[floor][:, None]).T
    mirrored = rays[floor].T * np.array([[1.0], [-1.0], [1.0]])
    seen, _ = scene.trace_columns(points, mirrored, None, 0.0)
    weight = 0.35 + 0.5 * (1 - rays[floor][:, 1]) ** 5
    expected = (seen.T * 255 - matte[floor]) * weight[:, None]
    assert np.corrcoef(shown.ravel(), expected.ravel())[0, 1] > 0.9


def test_specular_views_agree_with_the_true_erp_off_the_floor_but_not_on_it(quarter_rig, cache):
    group = sequence(quarter_rig, cache, 'specular')[2]
    floor = GRID.rays()[..., 1] > 0.3
    for i, (cam, image) in enumerate(zip(quarter_rig.cameras, group.images)):
        sampled, ok = reproject(cam, image, group.depth)
        assert psnr(sampled[ok & ~floor], group.erp[ok & ~floor]) >= 32.0, i
    # view-dependent light: the floor's reflection moves with the viewpoint (cameras off the body origin)
    off_floor = [psnr(*(x[ok & ~floor] for x in (s, group.erp))) for s, ok in
                 (reproject(c, im, group.depth) for c, im in zip(quarter_rig.cameras, group.images))]
    on_floor = [psnr(*(x[ok & floor] for x in (s, group.erp))) for s, ok in
                (reproject(c, im, group.depth) for c, im in zip(quarter_rig.cameras, group.images))]
    assert np.median(on_floor) < np.median(off_floor) - 2.0


# ---------------------------------------------------------------- untextured walls

def test_blank_walls_are_near_and_uniform_in_every_overlap(quarter_rig, cache):
    group = sequence(quarter_rig, cache, 'blank_walls')[2]
    elevation = np.degrees(np.arcsin(-GRID.rays()[..., 1]))
    rows = np.flatnonzero(np.abs(elevation[:, 0]) < 20.0)
    grey = cv2.cvtColor(group.erp, cv2.COLOR_RGB2GRAY).astype(float)
    for az in syn.OVERLAP_AZIMUTHS_DEG:
        centre = GRID.column_of(np.radians(az)) % GRID.width
        cols = band_columns(centre, scaled_px(40.0, GRID.width), GRID.width)
        d, g = group.depth[np.ix_(rows, cols)], grey[np.ix_(rows, cols)]
        assert d.min() >= 1.4 and d.max() <= 2.3, az
        # nothing to match: under half a grey level between neighbouring rows, and only the shading of
        # the (one or two) wall faces across the band
        assert np.median(np.abs(np.diff(g, axis=0))) < 0.5 and np.percentile(g, 95) - np.percentile(g, 5) < 12, az
    for i, (cam, image) in enumerate(zip(quarter_rig.cameras, group.images)):
        sampled, ok = reproject(cam, image, group.depth)
        assert psnr(sampled[ok], group.erp[ok]) >= 34.0, i


# ---------------------------------------------------------------- moving people, cameras triggered apart

def walker_pixels(group, cache, rig):
    """ERP pixels where the walkers are at the nominal time (the same room without them is deeper there)."""
    room = sequence(rig, cache, 'indoor')[group.index]
    return cv2.dilate((group.depth < room.depth - 1e-3).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0


def test_walkers_true_erp_is_the_nominal_time_and_late_cameras_differ_on_the_walkers(quarter_rig, cache):
    groups = sequence(quarter_rig, cache, 'walkers')
    group = groups[2]
    people = walker_pixels(group, cache, quarter_rig)
    assert 0.02 < people.mean() < 0.3
    assert not np.array_equal(groups[0].depth, group.depth)  # they walk
    for i, (cam, image) in enumerate(zip(quarter_rig.cameras, group.images)):
        sampled, ok = reproject(cam, image, group.depth)
        assert psnr(sampled[ok & ~people], group.erp[ok & ~people]) >= 30.0, i
        on_people = psnr(sampled[ok & people], group.erp[ok & people])
        if syn.WALKERS_TRIGGER_OFFSETS_S[i] == 0:
            assert on_people >= 30.0, i  # triggered on time: the walkers where the true ERP has them
        else:
            assert on_people < 28.0, i


def test_trigger_offset_moves_a_walker_by_its_projected_motion(cache):
    rig = load_camchain(CALIB).scaled(0.5)
    late, delay, k = 3, 0.08, 1
    synchronous = sequence(rig, cache, 'walkers', 2, trigger_offsets_s=())[k]
    triggered = sequence(rig, cache, 'walkers', 2, trigger_offsets_s=(0.0, 0.0, 0.0, delay))[k]
    for i in range(late):
        assert np.array_equal(synchronous.images[i], triggered.images[i])
    config = scenes.scene_config('walkers')
    scene = syn.SyntheticScene(config)
    cam = rig.cameras[late]
    poses = [synchronous.pose, syn.camera_pose(k, delay, 20.0, config.seed, **syn.scene_motion('walkers'))]
    images = [cv2.cvtColor(g.images[late], cv2.COLOR_RGB2GRAY).astype(np.float32) for g in (synchronous, triggered)]
    centre = poses[0].R_world_body @ cam.center_body + poses[0].p_world_body
    checked = 0
    for w in range(len(scene.primitives)):
        if not scene.primitives[w].moving:
            continue
        start = scene.at(k / 20.0).primitives[w]
        facing = np.array([centre[0] - start.x, 0.0, centre[2] - start.z])
        facing *= start.radius / np.linalg.norm(facing)  # the shirt's point nearest the camera, carried along
        uv = []
        for t, pose in zip((k / 20.0, k / 20.0 + delay), poses):
            walker = scene.at(t).primitives[w]
            world = np.array([walker.x, walker.y_bottom - 1.15, walker.z]) + facing
            body = pose.R_world_body.T @ (world - pose.p_world_body)
            point, ok = cam.model.project((cam.T_cam_body[:3, :3] @ body + cam.T_cam_body[:3, 3])[None])
            uv.append(point[0] if ok[0] else None)
        if uv[0] is None or uv[1] is None or not (40 < uv[0][0] < cam.width - 40 and 40 < uv[0][1] < cam.height - 40):
            continue
        expected = uv[1] - uv[0]
        x, y = np.rint(uv[0]).astype(int)
        half, reach = 6, 24
        patch = images[0][y - half:y + half + 1, x - half:x + half + 1]
        area = images[1][y - half - reach:y + half + reach + 1, x - half - reach:x + half + reach + 1]
        score = cv2.matchTemplate(area, patch, cv2.TM_SQDIFF)
        r, c = np.unravel_index(score.argmin(), score.shape)

        def vertex(a, b, m):  # sub-pixel minimum of a parabola through three scores
            return 0.5 * (a - b) / (a - 2 * m + b) if a - 2 * m + b > 0 else 0.0
        dc = vertex(score[r, c - 1], score[r, c + 1], score[r, c]) if 0 < c < score.shape[1] - 1 else 0.0
        dr = vertex(score[r - 1, c], score[r + 1, c], score[r, c]) if 0 < r < score.shape[0] - 1 else 0.0
        measured = np.array([c + dc - reach, r + dr - reach])
        assert np.linalg.norm(expected) > 4.0, w
        assert np.linalg.norm(measured - expected) < 1.0, (w, measured, expected)
        checked += 1
    assert checked >= 1


# ---------------------------------------------------------------- exposure and white balance

def test_exposure_scene_has_per_camera_exposure_and_white_balance(quarter_rig, cache):
    group = sequence(quarter_rig, cache, 'exposure')[2]
    room = sequence(quarter_rig, cache, 'indoor')[2]
    assert np.array_equal(group.erp, room.erp) and np.array_equal(group.depth, room.depth)
    gains = [syn.EXPOSURE_PHOTOMETRIC.gain(i) for i in range(len(quarter_rig))]
    assert len({tuple(np.round(g / g[1], 3)) for g in gains}) == len(quarter_rig)  # a colour cast per camera
    for i, (cam, image) in enumerate(zip(quarter_rig.cameras, group.images)):
        sampled, ok = reproject(cam, image, group.depth)
        linear = (group.erp[ok] > 20) & (sampled[ok] < 250)  # not dark, not clipped
        ratio = [np.median(sampled[ok][linear[:, c], c] / group.erp[ok][linear[:, c], c]) for c in range(3)]
        np.testing.assert_allclose(ratio, gains[i], rtol=0.03, err_msg=f'camera {i}')
        balanced = np.clip(sampled[ok] / gains[i], 0, 255)
        assert psnr(balanced[linear.all(axis=1)], group.erp[ok][linear.all(axis=1)]) >= 32.0, i
    field = syn.FIELD_PHOTOMETRIC
    assert scenes.scene_photometric('exposure', field) == field
    noisy = scenes.scene_photometric('exposure', syn.Photometric(noise_sigma=1.0))
    assert noisy.gains == syn.EXPOSURE_PHOTOMETRIC.gains and noisy.noise_sigma == 1.0
    assert syn.PHOTOMETRY['exposure'] == syn.EXPOSURE_PHOTOMETRIC


# ---------------------------------------------------------------- the rig's body in view

def test_rig_body_scene_is_low_flight_with_the_body_painted_in(quarter_rig, cache):
    group = sequence(quarter_rig, cache, 'rig_body')[2]
    plain = sequence(quarter_rig, cache, 'low_flight')[2]
    assert np.array_equal(group.erp, plain.erp) and np.array_equal(group.depth, plain.depth)  # no body in the truth
    for i, (cam, image, background) in enumerate(zip(quarter_rig.cameras, group.images, plain.images)):
        view = syn.body_view(cam, 0, i)
        body = view.truth if not cam.upside_down else view.truth[::-1, ::-1]
        clear = (cv2.dilate((view.alpha + view.blades > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) == 0)
        clear &= cv2.erode((background.max(axis=-1) > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        exposure = np.median(image[clear] / np.maximum(background[clear], 1.0))
        assert 0.85 <= exposure <= 1.15, i
        assert psnr(np.clip(background[clear] * exposure, 0, 255), image[clear]) >= 36.0, i  # exposure and noise
        assert body.mean() > 0.05, i
        assert np.abs(image[body].astype(float) - background[body] * exposure).mean() > 25.0, i
