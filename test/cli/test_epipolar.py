"""`openpano calib-check CAMCHAIN --epipolar-from BAG` (cli.epipolar): the depth estimate's matches
against the camchain's epipolar lines, on a bag of the synthetic rig: within the tolerance for the
true camchain, beyond it for the overlaps of a camera whose link is turned 2°."""
import cv2
import numpy as np
import yaml
from support import replay_bags as rb

from openpano_ros.cli.main import main

TOPICS = [f'/rig/cam{i}/image_raw' for i in range(4)]


def turned_link(camchain, camera: str, degrees: float):
    """The camchain with `camera`'s T_cn_cnm1 tilted `degrees` about its own centre (it and the
    cameras chained after it move against the ones before)."""
    chain = yaml.safe_load(camchain.read_text())
    transform = np.array(chain[camera]['T_cn_cnm1'], float)
    turn, _ = cv2.Rodrigues(np.array([1.0, 0.0, 0.3]) / np.linalg.norm([1.0, 0.0, 0.3]) * np.radians(degrees))
    transform[:3] = turn @ transform[:3]
    chain[camera]['T_cn_cnm1'] = transform.tolist()
    path = camchain.with_name(f'turned_{camchain.name}')
    path.write_text(yaml.safe_dump(chain, sort_keys=False))
    return path


def verdicts(text: str) -> dict[int, tuple[float, bool]]:
    """overlap -> (degrees, ok) from the command's lines."""
    out = {}
    for line in text.splitlines():
        if line.startswith('  overlap '):
            index = int(line.split()[1])
            out[index] = (float(line.split('median ')[1].split(' deg')[0]), line.endswith(', ok'))
    return out


def test_the_epipolar_check_passes_the_true_camchain_and_flags_a_turned_camera(tmp_path, capsys):
    camchain = rb.scaled_camchain(tmp_path / 'camchain.yaml', TOPICS)
    bag = rb.write_records(tmp_path / 'bag', rb.camera_records(TOPICS, rb.stamps(3), rb.synthetic_images(3)))
    args = ['--epipolar-from', str(bag), '--epipolar-groups', '2', '--width', '640']
    assert main(['calib-check', str(camchain), *args, '--strict']) == 0
    true = verdicts(capsys.readouterr().out)
    assert len(true) == 4 and all(ok and degrees < 0.3 for degrees, ok in true.values()), true

    turned = turned_link(camchain, 'cam2', 2.0)  # cam2 and cam3 turn against cam0 and cam1
    assert main(['calib-check', str(turned), *args]) == 0  # a warning, not an error, without --strict
    text = capsys.readouterr().out
    found = verdicts(text)
    off = {k for k, (_, ok) in found.items() if not ok}
    assert off and off != set(found), found  # the overlaps across the turned link, not the one within it
    assert all(found[k][0] > 0.75 for k in off) and 'recalibrate the extrinsics' in text
    assert main(['calib-check', str(turned), *args, '--strict']) == 1
