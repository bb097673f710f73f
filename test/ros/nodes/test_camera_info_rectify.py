"""The README's CameraInfo example: cv2.fisheye on the published K and D rectifies exactly. Dots drawn
where the camchain's own model projects known rays land, in the rectified view, where the pinhole
matrix P puts the same rays."""
import re

import cv2
import numpy as np
from support.paths import README

from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.paths import default_calib
from openpano_ros.ros import conversions


def readme_rectify():
    text = README.read_text()
    block = re.search(r'\*\*CameraInfo\.\*\*.*?```python\n(.*?)```', text, re.S).group(1)
    namespace = {}
    exec(block, namespace)  # noqa: S102 - the README's own example
    return namespace['rectify']


def test_readme_fisheye_rectification_puts_rays_where_the_pinhole_matrix_does():
    rectify = readme_rectify()
    camera = load_camchain(default_calib()).cameras[1]
    info = conversions.camera_info_msg(conversions.camera_info_fields(camera), 0, 'pano_cam1')
    assert info.distortion_model == 'equidistant'
    # rays within the 100 deg view: a 5 x 4 grid of directions in the camera frame
    tx, ty = np.meshgrid(np.linspace(-0.9, 0.9, 5), np.linspace(-0.7, 0.7, 4))
    rays = np.stack([tx.ravel(), ty.ravel(), np.ones(tx.size)], axis=-1)
    fisheye_uv, valid = camera.model.project(rays)
    assert valid.all()
    image = np.zeros((camera.height, camera.width), np.uint8)
    for u, v in fisheye_uv:
        cv2.circle(image, (round(u), round(v)), 3, 255, -1)
    view, P = rectify(image, info)
    expected = (P @ rays.T).T[:, :2]
    count, _, _, centroids = cv2.connectedComponentsWithStats((view > 40).astype(np.uint8))
    found = centroids[1:]
    assert count - 1 == len(rays)
    nearest = np.array([found[np.argmin(np.linalg.norm(found - e, axis=1))] for e in expected])
    # the dots were drawn at rounded pixels: up to 0.5 px there, scaled by the view's magnification
    assert np.abs(nearest - expected).max() < 1.5
    # the model itself is exact: cv2.fisheye maps the camchain model's sub-pixel projections to P's
    K, D = np.array(info.k).reshape(3, 3), np.array(info.d[:4])
    exact = cv2.fisheye.undistortPoints(fisheye_uv.reshape(-1, 1, 2), K, D, P=P).reshape(-1, 2)
    assert np.abs(exact - expected).max() < 1e-6
    # against the plumb_bob reading of the same D (what Python image_geometry does): far off
    plumb_bob = cv2.undistortPoints(fisheye_uv.reshape(-1, 1, 2), np.array(info.k).reshape(3, 3),
                                    np.array([*info.d[:4], 0.0]), P=P).reshape(-1, 2)
    assert np.linalg.norm(plumb_bob - expected, axis=1).max() > 20
