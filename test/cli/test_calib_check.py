
import cv2
import numpy as np
from support.paths import CALIB

from openpano_ros.cli.calib_check import coverage_shares
from openpano_ros.cli.main import main
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain


def expected_coverage(rig, grid: ErpGrid, radius: float = 30.0) -> np.ndarray:
    """Cameras whose field of view contains the 30 m point of each ERP ray, from geometry alone."""
    points = grid.rays() * radius
    count = np.zeros(grid.shape, np.uint8)
    for cam in rig.cameras:
        v = points - cam.center_body
        cos_angle = (v @ cam.axis_body) / np.linalg.norm(v, axis=-1)
        count += cos_angle >= np.cos(np.radians(cam.model.fov_deg / 2))
    return count


def test_coverage_matches_geometry():
    rig = load_camchain(CALIB)
    grid = ErpGrid(640, 320)
    coverage = ProjectionBank(rig, grid, radii=(30.0,)).coverage()
    expected = expected_coverage(rig, grid)
    assert (coverage != expected).mean() < 0.002  # pixels exactly on a field-of-view boundary
    shares = coverage_shares(coverage)
    assert shares[:2] == [0.0, 0.0]
    assert abs(shares[3] - (expected >= 3).mean()) < 0.002


def test_calib_check_command(tmp_path, capsys):
    out = tmp_path / 'coverage.png'
    assert main(['calib-check', str(CALIB), '--out', str(out), '--width', '320']) == 0
    text = capsys.readouterr().out
    assert 'cam0: pinhole/equidistant' in text and 'yaw  -45.00' in text and 'yaw +135.00' in text
    assert '0.0 % / 0.0 %' in text
    image = cv2.imread(str(out))
    assert image.shape == (160, 320, 3)


def test_calib_check_reports_bad_file(tmp_path, capsys):
    bad = tmp_path / 'broken.yaml'
    bad.write_text('cam0: {camera_model: pinhole}\n')
    assert main(['calib-check', str(bad), '--out', str(tmp_path / 'x.png')]) == 2
    assert 'broken.yaml: cam0.intrinsics: missing key' in capsys.readouterr().err


def test_calib_check_lists_overlaps_with_their_width(tmp_path, capsys):
    assert main(['calib-check', str(CALIB), '--out', str(tmp_path / 'c.png'), '--width', '640']) == 0
    text = capsys.readouterr().out
    # 200 degree fields 90 degrees apart share 110 degrees: 196 of 640 columns on the horizon
    widths = [int(line.split(', ')[1].split(' px')[0]) for line in text.splitlines() if line.startswith('  overlap ')]
    assert len(widths) == 4 and all(192 <= w <= 196 for w in widths)
    assert '  overlap 1: cam0 | cam1 at column 320.0' in text and 'warning' not in text


def test_calib_check_reports_the_camera_info_fit(tmp_path, capsys):
    chain = tmp_path / 'omni.yaml'
    chain.write_text('cam0:\n  camera_model: omni\n  intrinsics: [1.8, 1100.0, 1103.0, 641.2, 358.7]\n'
                     '  distortion_model: radtan\n  distortion_coeffs: [-0.06, 0.09, 0.0003, -0.0002]\n'
                     '  resolution: [1280, 720]\n')
    assert main(['calib-check', str(chain), '--out', str(tmp_path / 'c.png'), '--width', '320']) == 0
    text = capsys.readouterr().out
    line = next(line for line in text.splitlines() if 'CameraInfo: equidistant fit' in line)
    max_px = float(line.split('max ')[1].split(' px')[0])
    rms_px = float(line.split('RMS ')[1].split(' px')[0])
    assert 0 < rms_px <= max_px < 0.5 and 'over 0..100.0 deg' in line
    # one camera sees 28 % of the ERP: a warning
    assert 'warning: ' + str(chain) + ': 72.0 % of the ERP is seen by no camera' in text
