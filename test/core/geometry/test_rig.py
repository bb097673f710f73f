from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from support.paths import CALIB

from openpano_ros.core.geometry.rig import CalibrationError, load_camchain, rig_from_dict, rotation_angle_deg


@pytest.fixture()
def camchain() -> dict:
    return yaml.safe_load(CALIB.read_text())


def write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / 'camchain.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def test_default_rig_geometry():
    rig = load_camchain(CALIB)
    assert rig.body_frame == 'imu' and not rig.warnings
    azimuths = [np.degrees(np.arctan2(c.axis_body[0], c.axis_body[2])) for c in rig.cameras]
    assert np.allclose(azimuths, [-45, 45, 135, -135])
    assert np.allclose(rig.cameras[0].center_body, 0)
    # optical centres 0.14 m from the frame centre on the diagonals: 0.198 m apart around the ring
    spacing = [np.linalg.norm(rig.cameras[i].center_body - rig.cameras[i - 1].center_body) for i in range(4)]
    assert np.allclose(spacing, 0.14 * np.sqrt(2), atol=1e-6)
    assert [c.rostopic for c in rig.cameras] == [f'pano/cam{i}/image_raw' for i in range(4)]  # a namespace moves them


def test_body_frame_choices(camchain):
    cam0 = rig_from_dict(camchain, body_frame='cam0')
    assert np.allclose(cam0.cameras[0].T_cam_body, np.eye(4))
    turned = rig_from_dict(camchain, body_rpy_deg=(0, 0, 45))
    # positive yaw turns the ERP centre to the right: the front-right camera now looks ahead
    assert np.allclose(turned.cameras[1].axis_body, [0, 0, 1], atol=1e-9)
    assert np.allclose(turned.cameras[0].axis_body, [-1, 0, 0], atol=1e-9)
    del camchain['cam0']['T_cam_imu']
    assert rig_from_dict(camchain).body_frame == 'cam0'


def test_chain_and_imu_disagreement_warns(camchain):
    t = np.array(camchain['cam2']['T_cam_imu'])
    t[0, 3] += 0.02
    camchain['cam2']['T_cam_imu'] = t.tolist()
    rig = rig_from_dict(camchain, where='x.yaml')
    assert len(rig.warnings) == 1 and 'cam2' in rig.warnings[0] and 'using the chain' in rig.warnings[0]


def test_missing_chain_is_derived_from_imu(camchain):
    reference = rig_from_dict(camchain)
    del camchain['cam1']['T_cn_cnm1']
    derived = rig_from_dict(camchain)
    assert np.allclose(derived.cameras[1].T_cam_body, reference.cameras[1].T_cam_body, atol=1e-9)


@pytest.mark.parametrize('camera, key, value, message', [
    ('cam1', 'intrinsics', None, 'cam1.intrinsics: missing key'),
    ('cam2', 'intrinsics', [300.0, 300.0, 639.5], 'cam2.intrinsics: pinhole needs 4 values, got 3'),
    ('cam3', 'distortion_coeffs', [0.1, 0.2], 'cam3.distortion_coeffs: equidistant needs 4 values'),
    ('cam0', 'camera_model', 'kb4', 'cam0.camera_model: kb4 with distortion_model equidistant is not supported'),
    ('cam1', 'resolution', [1280], 'cam1.resolution: expected 2 values, got 1'),
    ('cam2', 'resolution', [1280.5, 1088], 'cam2.resolution[0]: must be an integer within 16..16384, got 1280.5'),
    ('cam2', 'T_cn_cnm1', [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], 'cam2.T_cn_cnm1: must be a 4x4 matrix'),
    ('cam3', 'T_cn_cnm1', [[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
     'cam3.T_cn_cnm1: not a rigid transform'),
    ('cam1', 'T_cam_imu', [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
     'cam1.T_cam_imu: not a rigid transform'),
    ('cam0', 'intrinsics', ['a', 1, 2, 3], "cam0.intrinsics[0]: must be a number, got 'a'"),
    ('cam0', 'intrinsics', 300.0, 'cam0.intrinsics: must be a list of numbers, got 300.0'),
    ('cam1', 'upside_down', 'yes', 'cam1.upside_down: must be true or false'),
])
def test_malformed_camchain_names_camera_and_key(tmp_path, camchain, camera, key, value, message):
    if value is None:
        del camchain[camera][key]
    else:
        camchain[camera][key] = value
    path = write(tmp_path, camchain)
    with pytest.raises(CalibrationError) as info:
        load_camchain(path)
    assert str(path) in str(info.value)
    assert message in str(info.value)


def test_missing_camera_and_chain(tmp_path, camchain):
    del camchain['cam2']
    with pytest.raises(CalibrationError, match='camera cam2 is missing'):
        load_camchain(write(tmp_path, camchain))
    camchain = yaml.safe_load(CALIB.read_text())
    del camchain['cam1']['T_cn_cnm1'], camchain['cam1']['T_cam_imu']
    with pytest.raises(CalibrationError, match='cam1.T_cn_cnm1: missing key'):
        load_camchain(write(tmp_path, camchain))


def test_unreadable_files(tmp_path):
    with pytest.raises(CalibrationError, match='nope.yaml: cannot read calibration'):
        load_camchain(tmp_path / 'nope.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('cam0: [unclosed')
    with pytest.raises(CalibrationError, match='bad.yaml: not valid YAML'):
        load_camchain(bad)


def test_mask_and_image_shape_checks(tmp_path, camchain):
    mask = np.full((1088, 1280), 255, np.uint8)
    mask[:100] = 0
    cv2.imwrite(str(tmp_path / 'mask0.png'), mask)
    camchain['cam0']['mask'] = 'mask0.png'
    rig = load_camchain(write(tmp_path, camchain))
    assert rig.cameras[0].mask is not None and not rig.cameras[0].mask[:100].any()
    camchain['cam1']['mask'] = 'missing.png'
    with pytest.raises(CalibrationError, match='cam1.mask: cannot read mask image'):
        load_camchain(write(tmp_path, camchain))
    shape_error = r'cam0 \(/pano/cam0/image_raw\): image is 640x480, calibration resolution is 1280x1088'
    with pytest.raises(ValueError, match=shape_error):
        rig.cameras[0].check_image_shape((480, 640, 3), '/pano/cam0/image_raw')


def test_coverage_warnings_are_logged(caplog, camchain):
    for i in range(4):
        camchain[f'cam{i}']['fov_deg'] = 60.0
    with caplog.at_level('WARNING', logger='openpano_ros.core.geometry.rig'):
        rig = rig_from_dict(camchain, where='x.yaml')
    assert [r.getMessage() for r in caplog.records] == list(rig.warnings) and len(rig.warnings) == 5
    caplog.clear()
    rig_from_dict(camchain, where='x.yaml', log_warnings=False)
    assert not caplog.records


def test_rostopics_of_the_built_in_rig():
    from openpano_ros.core.geometry.rig import camchain_rostopics
    assert camchain_rostopics(CALIB) == [f'pano/cam{i}/image_raw' for i in range(4)]


def test_a_perturbed_rig_turns_every_camera_by_the_angle_about_its_centre():
    rig = load_camchain(CALIB)
    turned = rig.rotations_perturbed(0.5, seed=3)
    axes = []
    for cam, off in zip(rig.cameras, turned.cameras):
        relative = off.T_cam_body[:3, :3] @ cam.T_cam_body[:3, :3].T
        assert rotation_angle_deg(relative) == pytest.approx(0.5, abs=1e-6)
        np.testing.assert_allclose(off.center_body, cam.center_body, atol=1e-12)
        axes.append(cv2.Rodrigues(relative)[0].ravel())
    assert min(np.linalg.norm(a - b) for a, b in zip(axes, axes[1:])) > 1e-4  # an axis of its own each
    again = rig.rotations_perturbed(0.5, seed=3)
    assert all(np.array_equal(a.T_cam_body, b.T_cam_body) for a, b in zip(turned.cameras, again.cameras))
    other = rig.rotations_perturbed(0.5, seed=4)
    assert not np.array_equal(other.cameras[0].T_cam_body, turned.cameras[0].T_cam_body)
    assert len({rig.fingerprint, turned.fingerprint, other.fingerprint}) == 3  # bank caches keep them apart
