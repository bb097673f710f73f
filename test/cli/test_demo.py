"""`openpano demo` end to end on a scaled-down rig: processes, DDS, PNGs and the printed summary."""
import os
import subprocess
import sys

import cv2


def test_demo_writes_erps_and_reports(small, tmp_path):
    out = tmp_path / 'demo'
    cmd = [sys.executable, '-m', 'openpano_ros.cli.main', 'demo', '--seconds', '3', '--every', '5', '--out', str(out),
           '--calib', small['calib'], '--cache-dir', small['cache'], '--groups', str(small['n_groups']),
           '--erp-width', '320', '--erp-height', '160']
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert 'output rate' in result.stdout and 'drop' in result.stdout and 'latency median' in result.stdout
    erps = sorted(out.glob('erp_*.png'))
    assert len(erps) >= 5
    image = cv2.imread(str(erps[-1]))
    assert image.shape == (160, 320, 3) and image.mean() > 20
    assert cv2.imread(str(out / 'coverage.png'), cv2.IMREAD_GRAYSCALE).max() > 0
