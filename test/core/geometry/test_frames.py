"""Static TF frames against the rig: camera poses, the rig's own projection, sectors, quaternions."""

import numpy as np
import pytest
from support.paths import CALIB

from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.frames import quaternion_xyzw, rig_frames
from openpano_ros.core.geometry.rig import load_camchain, rig_from_dict
from openpano_ros.core.geometry.sectors import SectorSampler


def _matrix(q):
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_default_rig_frames_match_the_frame_geometry():
    # optical centres 0.14 m from the frame centre on the diagonals; B: x right, y down, z forward at cam0
    frames = rig_frames(load_camchain(CALIB))
    assert [(f.parent, f.child) for f in frames] == [('pano_body', f'pano_cam{i}') for i in range(4)]
    d = 0.14 * np.sqrt(2)
    expected_origins = [(0, 0, 0), (d, 0, 0), (d, 0, -d), (0, 0, -d)]  # front-left, front-right, rear-right, rear-left
    expected_axes = [(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1)]  # optical axes on the diagonals
    for frame, origin, axis in zip(frames, expected_origins, expected_axes):
        np.testing.assert_allclose(frame.translation, origin, atol=1e-9)
        np.testing.assert_allclose(frame.rotation[:, 2], np.array(axis) / np.sqrt(2), atol=1e-9)
        np.testing.assert_allclose(frame.rotation[:, 1], (0, 1, 0), atol=1e-9)  # image down = body down


@pytest.mark.parametrize('body_rpy', [(0.0, 0.0, 0.0), (3.0, -7.0, 25.0)])
def test_transforming_with_the_tf_equals_the_rig_camera_transform(body_rpy):
    rig = load_camchain(CALIB, 'auto', body_rpy)
    rng = np.random.default_rng(4)
    for cam, frame in zip(rig.cameras, rig_frames(rig)):
        # pixels -> rays in the camera -> points at 0.5..20 m -> body frame through the TF
        uv = np.column_stack([rng.uniform(0, cam.width - 1, 50), rng.uniform(0, cam.height - 1, 50)])
        rays, valid = cam.model.unproject(uv)
        points_cam = rays[valid] * rng.uniform(0.5, 20.0, (int(valid.sum()), 1))
        points_body = frame.to_parent(points_cam)
        # the rig's own transform takes them back, and the camera model projects them to the same pixels
        back = points_body @ cam.T_cam_body[:3, :3].T + cam.T_cam_body[:3, 3]
        np.testing.assert_allclose(back, points_cam, atol=1e-9)
        projected, ok = cam.model.project(back)
        assert ok.all()
        np.testing.assert_allclose(projected, uv[valid], atol=1e-6)
        np.testing.assert_allclose(_matrix(frame.quaternion_xyzw), frame.rotation, atol=1e-12)


def test_chain_pose_by_hand():
    # cam1 = cam0 turned +90 deg about y and shifted: T_c1_c0 = [Ry(90) | (0.1, 0, -0.2)], no IMU: B = cam0
    camera = {'camera_model': 'pinhole', 'intrinsics': [100.0, 100.0, 49.5, 39.5], 'distortion_model': 'equidistant',
              'distortion_coeffs': [0.0] * 4, 'resolution': [100, 80]}
    chain = [[0, 0, 1, 0.1], [0, 1, 0, 0], [-1, 0, 0, -0.2], [0, 0, 0, 1]]
    rig = rig_from_dict({'cam0': camera, 'cam1': dict(camera, T_cn_cnm1=chain)})
    cam0, cam1 = rig_frames(rig, 'base', 'cam')
    assert (cam1.parent, cam1.child) == ('base', 'cam1')
    np.testing.assert_allclose(cam0.translation, 0, atol=1e-12)
    np.testing.assert_allclose(cam0.quaternion_xyzw, (0, 0, 0, 1), atol=1e-12)
    np.testing.assert_allclose(cam1.translation, (-0.2, 0, -0.1), atol=1e-12)  # -R^T t
    np.testing.assert_allclose(cam1.quaternion_xyzw, (0, -np.sqrt(0.5), 0, np.sqrt(0.5)), atol=1e-12)  # Ry(-90)


def test_sector_frames_look_at_their_yaw():
    grid = ErpGrid(720, 360)
    sampler = SectorSampler(grid, count=6, fov_deg=80, size=(40, 30))
    rig = load_camchain(CALIB)
    frames = rig_frames(rig, sector_views=sampler.views, sector_prefix='sec')
    sectors = frames[len(rig):]
    assert [f.child for f in sectors] == [f'sec{k}' for k in range(6)]
    for k, frame in enumerate(sectors):
        yaw = np.radians(60.0 * k)
        np.testing.assert_allclose(frame.translation, 0)
        axis = frame.to_parent([0.0, 0.0, 1.0])
        np.testing.assert_allclose(axis, (np.sin(yaw), 0, np.cos(yaw)), atol=1e-12)
        u, v = grid.pixels(axis)
        assert u % grid.width == pytest.approx((grid.width / 2 + 60.0 * k * grid.width / 360) % grid.width, abs=1e-6)
        assert v == pytest.approx((grid.height - 1) / 2)
        np.testing.assert_allclose(frame.to_parent([0.0, 1.0, 0.0]), (0, 1, 0), atol=1e-12)  # image down = B down


@pytest.mark.parametrize('axis', [0, 1, 2])
@pytest.mark.parametrize('angle_deg', [0.0, 30.0, 90.0, 179.0, 180.0, -120.0])
def test_quaternion_of_axis_rotations(axis, angle_deg):
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    j, k = (axis + 1) % 3, (axis + 2) % 3
    rotation = np.eye(3)
    rotation[j, j], rotation[j, k], rotation[k, j], rotation[k, k] = c, -s, s, c
    q = quaternion_xyzw(rotation)
    expected = np.zeros(4)
    expected[axis], expected[3] = np.sin(a / 2), np.cos(a / 2)
    expected = -expected if expected[3] < 0 else expected
    if abs(expected[3]) < 1e-12:  # 180 deg: q and -q are the same rotation
        expected = expected if np.dot(q, expected) > 0 else -expected
    np.testing.assert_allclose(q, expected, atol=1e-12)
    np.testing.assert_allclose(_matrix(q), rotation, atol=1e-12)
