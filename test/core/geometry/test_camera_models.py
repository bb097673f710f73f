import cv2
import numpy as np
import pytest

from openpano_ros.core.geometry.camera_models import make_camera_model
from openpano_ros.core.geometry.equidistant_fit import fit_equidistant
from openpano_ros.ros.conversions import camera_info_fields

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


# an omni-radtan rig as Kalibr calibrates a 1280x720 fisheye (xi and focal lengths of that order, small tangential)
OMNI_1280X720 = dict(camera_model='omni', intrinsics=[1.8, 1100.0, 1103.0, 641.2, 358.7], distortion_model='radtan',
                     distortion_coeffs=[-0.06, 0.09, 3e-4, -2e-4], resolution=(1280, 720))


def rays_in_image(cam, n: int = 40000, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Random directions in the field of view that the true model projects into the image, and their pixels."""
    rays = sphere_directions(cam.fov_deg / 2, n=n, seed=seed)
    uv, valid = cam.project(rays)
    keep = valid & cam.in_image(uv)
    return rays[keep], uv[keep]


@pytest.mark.parametrize('spec', [OMNI_1280X720, MODELS['omni_small_xi'], MODELS['ds'], MODELS['eucm']],
                         ids=['omni-radtan', 'omni-none', 'ds', 'eucm'])
def test_fitted_equidistant_reprojects_the_true_model_within_half_a_pixel(spec):
    cam = make_camera_model(**spec)
    fit = fit_equidistant(cam)
    rays, uv = rays_in_image(cam)
    error = np.linalg.norm(fit.project(rays) - uv, axis=-1)
    assert error.max() < 0.5
    # the reported error is the error over the field: independent samples agree with it
    assert abs(error.max() - fit.max_px) < 0.05 and abs(np.sqrt(np.mean(error ** 2)) - fit.rms_px) < 0.02
    assert fit.max_angle_deg == pytest.approx(min(cam.fov_deg / 2, np.degrees(np.arccos(rays[:, 2])).max()), abs=0.5)


def test_camera_info_of_an_omni_camera_works_with_opencv_fisheye():
    """What image_geometry does with an `equidistant` CameraInfo: cv2.fisheye with K and D."""
    cam = make_camera_model(**OMNI_1280X720)
    info = camera_info_fields(type('Camera', (), {'model': cam})())
    assert info['distortion_model'] == 'equidistant' and len(info['d']) == 4
    assert (info['width'], info['height']) == (1280, 720)
    k = np.array(info['k']).reshape(3, 3)
    # Mei's small-angle focal length is fu / (1 + xi)
    assert k[0, 0] == pytest.approx(1100.0 / 2.8, rel=0.01) and k[1, 1] == pytest.approx(1103.0 / 2.8, rel=0.01)
    rays, uv = rays_in_image(cam)
    front = rays[:, 2] > np.cos(np.radians(89.0))  # OpenCV's fisheye projects through x/z
    theirs, _ = cv2.fisheye.projectPoints(rays[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k,
                                          np.array(info['d']))
    assert np.linalg.norm(theirs.reshape(-1, 2) - uv[front], axis=-1).max() < 0.5
    undistorted = cv2.fisheye.undistortPoints(uv[front].reshape(-1, 1, 2), k, np.array(info['d']))
    lifted = np.concatenate([undistorted.reshape(-1, 2), np.ones((front.sum(), 1))], axis=1)
    lifted /= np.linalg.norm(lifted, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.sum(lifted * rays[front], axis=1), -1, 1)))
    assert angle.max() < np.degrees(0.5 / k[0, 0])  # back to the ray within half a pixel's angle (theta_d ~ theta)


@pytest.mark.parametrize('kwargs, message', [
    (dict(EQUI, intrinsics=[300.0, float('nan'), 639.5, 543.5]), r'intrinsics\[1\]: must be a finite number, got nan'),
    (dict(EQUI, intrinsics=[-3.0, 300.0, 639.5, 543.5]),
     r'intrinsics\[0\]: focal length fu must be > 0 and <= 128000, got -3'),
    (dict(EQUI, distortion_coeffs=[0.0, 0.0, 11.0, 0.0]), r'distortion_coeffs\[2\]: k3 must be >= -10 and <= 10'),
    (dict(EQUI, resolution=(8, 1088)), r'resolution\[0\]: must be an integer within 16..16384, got 8'),
    (dict(EQUI, fov_deg=float('inf')), r'fov_deg: must be in \(0, 360\], got inf'),
    (dict(MODELS['ds'], intrinsics=[-1.5, 0.58, 340.0, 340.0, 640.0, 544.0]), r'intrinsics\[0\]: xi must be >= -1'),
    (dict(MODELS['pinhole'], distortion_coeffs=[150.0, 0, 0, 0]), r'distortion_coeffs\[0\]: k1 must be >= -100'),
])
def test_out_of_range_parameters_are_refused_with_their_index(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_camera_model(**kwargs)
