import cv2
import numpy as np
import pytest

from openpano_ros.core.geometry.camera_models import make_camera_model

RES = (1280, 1088)
EQUI = dict(camera_model='pinhole', intrinsics=[300.0, 301.0, 639.5, 543.5], distortion_model='equidistant',
            distortion_coeffs=[-0.012, 0.003, -0.0005, 0.00002], resolution=RES)
MODELS = {
    'equi': EQUI,
    'omni': dict(camera_model='omni', intrinsics=[1.6, 780.0, 781.0, 640.0, 544.0], distortion_model='radtan',
                 distortion_coeffs=[-0.05, 0.01, 0.0004, -0.0003], resolution=RES),
    'omni_small_xi': dict(camera_model='omni', intrinsics=[0.8, 520.0, 520.0, 640.0, 544.0],
                          distortion_model='none', distortion_coeffs=[], resolution=RES),
    'ds': dict(camera_model='ds', intrinsics=[-0.2, 0.58, 340.0, 340.0, 640.0, 544.0], distortion_model='none',
               distortion_coeffs=[], resolution=RES),
    'eucm': dict(camera_model='eucm', intrinsics=[0.63, 1.05, 360.0, 360.0, 640.0, 544.0],
                 distortion_model='none', distortion_coeffs=[], resolution=RES),
    'pinhole': dict(camera_model='pinhole', intrinsics=[600.0, 600.0, 640.0, 544.0], distortion_model='radtan',
                    distortion_coeffs=[-0.2, 0.05, 0.001, -0.001], resolution=RES, fov_deg=100.0),
}


def sphere_directions(max_angle_deg: float, n: int = 20000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    angle = np.radians(max_angle_deg) * np.sqrt(rng.uniform(0, 1, n))
    azimuth = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.sin(angle) * np.cos(azimuth), np.sin(angle) * np.sin(azimuth), np.cos(angle)], -1)


def test_equidistant_matches_opencv_fisheye_over_200_degrees():
    cam = make_camera_model(**EQUI)
    k = np.array([[cam.fu, 0, cam.cu], [0, cam.fv, cam.cv], [0, 0, 1]])
    d = np.array(EQUI['distortion_coeffs'])
    front = sphere_directions(89.0)
    ours, valid = cam.project(front)
    assert valid.all()
    theirs, _ = cv2.fisheye.projectPoints(front.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, d)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-3
    # undistortPoints returns x/z, y/z, defined beyond 90 degrees, but OpenCV clamps theta_d to pi/2
    rays = sphere_directions(100.0)
    pixels, valid = cam.project(rays)
    assert valid.all()
    theta_d = np.hypot((pixels[:, 0] - cam.cu) / cam.fu, (pixels[:, 1] - cam.cv) / cam.fv)
    usable = theta_d < np.pi / 2 - 1e-3
    assert np.degrees(np.arccos(rays[usable, 2])).max() > 91.0
    normalized = cv2.fisheye.undistortPoints(pixels[usable].reshape(-1, 1, 2), k, d,
                                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14))
    normalized = normalized.reshape(-1, 2)
    sign = np.sign(rays[usable, 2:])
    back, _ = cam.project(np.concatenate([normalized, np.ones((len(normalized), 1))], 1) * sign)
    assert np.abs(back - pixels[usable]).max() < 1e-3
    # the whole 200 degree field against the Kannala-Brandt formula written out per point
    theta = np.arccos(rays[:, 2])
    k1, k2, k3, k4 = d
    r_d = theta + k1 * theta ** 3 + k2 * theta ** 5 + k3 * theta ** 7 + k4 * theta ** 9
    psi = np.arctan2(rays[:, 1], rays[:, 0])
    expected = np.stack([cam.fu * r_d * np.cos(psi) + cam.cu, cam.fv * r_d * np.sin(psi) + cam.cv], -1)
    assert np.abs(pixels - expected).max() < 1e-3
    lifted, ok = cam.unproject(pixels)
    assert ok.all() and np.abs(lifted - rays).max() < 1e-7


@pytest.mark.parametrize('name', sorted(MODELS))
def test_project_unproject_round_trip(name):
    cam = make_camera_model(**MODELS[name])
    rays = sphere_directions(cam.fov_deg / 2, seed=1)
    uv, valid = cam.project(rays * 3.7)
    assert valid.mean() > 0.5
    lifted, ok = cam.unproject(uv[valid])
    assert ok.all()
    assert np.abs(lifted - rays[valid]).max() < 1e-6
    grid = np.stack(np.meshgrid(np.arange(0, RES[0], 7.3), np.arange(0, RES[1], 5.1)), -1).reshape(-1, 2)
    rays, ok = cam.unproject(grid)
    assert ok.mean() > 0.2
    back, valid = cam.project(rays[ok])
    assert valid.all()
    assert np.abs(back - grid[ok]).max() < 1e-3


def test_field_of_view_limit_applies():
    cam = make_camera_model(**EQUI, fov_deg=180.0)
    angles = np.radians([89.0, 91.0])
    _, valid = cam.project(np.stack([np.sin(angles), 0 * angles, np.cos(angles)], -1))
    assert valid.tolist() == [True, False]


def test_omni_fold_back_guard():
    cam = make_camera_model(**MODELS['omni'], fov_deg=360.0)
    limit = np.degrees(np.arccos(-1 / 1.6))  # 128.7 degrees from the optical axis
    angles = np.radians([limit - 1.0, limit + 1.0, 170.0])
    uv, valid = cam.project(np.stack([np.sin(angles), 0 * angles, np.cos(angles)], -1))
    assert valid.tolist() == [True, False, False]
    # beyond the fold the projection would land back inside the image: the guard keeps it out
    assert np.isfinite(uv[2]).all() and abs(uv[2, 0] - cam.cu) < abs(uv[0, 0] - cam.cu)


def test_shapes_and_unknown_models_are_clear_errors():
    cam = make_camera_model(**EQUI)
    with pytest.raises(ValueError, match=r'points must have shape \(\.\.\., 3\)'):
        cam.project(np.zeros((5, 2)))
    with pytest.raises(ValueError, match='camera_model: kb8 with distortion_model none is not supported'):
        make_camera_model('kb8', [1, 1, 1, 1], 'none', [], RES)
    with pytest.raises(ValueError, match='intrinsics: omni needs 5'):
        make_camera_model('omni', [1, 1, 1, 1], 'radtan', [0, 0, 0, 0], RES)
    with pytest.raises(ValueError, match='distortion_coeffs: equidistant needs 4'):
        make_camera_model('pinhole', [1, 1, 1, 1], 'equidistant', [0, 0], RES)


def test_scaled_camera_keeps_geometry():
    cam = make_camera_model(**EQUI)
    half = cam.scaled(0.5)
    rays = sphere_directions(95.0, n=100)
    full_uv, _ = cam.project(rays)
    half_uv, _ = half.project(rays)
    assert (half.width, half.height) == (640, 544)
    assert np.abs((full_uv + 0.5) * 0.5 - 0.5 - half_uv).max() < 1e-9
