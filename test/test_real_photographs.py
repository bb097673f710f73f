"""`openpano evaluate` on real photographs (../shared/real_data, read-only; skipped where absent):
the stacked Ricoh Theta S office rig, four omni-radtan lenses, its one instant repeated as a bag."""
from pathlib import Path

import cv2
import pytest
from support.replay_bags import camera_records, stamps, write_records

from openpano_ros.cli.evaluate import options
from openpano_ros.cli.main import build_parser
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.evaluation.evaluate import evaluate
from openpano_ros.evaluation.metrics import nan_median

RICOH = Path(__file__).resolve().parents[2] / 'shared' / 'real_data' / 'ricoh_theta_s_stereo'


@pytest.fixture(scope='module')
def ricoh(tmp_path_factory):
    if not (RICOH / 'camchain.yaml').is_file():
        pytest.skip(f'real photographs absent: {RICOH} (see ../shared/real_data/README.md)')
    rig = load_camchain(RICOH / 'camchain.yaml')
    images = [[cv2.cvtColor(cv2.imread(str(RICOH / f'cam{i}' / '0000.png')), cv2.COLOR_BGR2RGB)
               for i in range(len(rig))]]
    bag = write_records(tmp_path_factory.mktemp('ricoh') / 'office',
                        camera_records([c.rostopic for c in rig.cameras], stamps(4), images * 4))
    args = build_parser().parse_args(['evaluate', '--bag', str(bag), '--calib', str(RICOH / 'camchain.yaml'),
                                      '--groups', '4', '--methods', 'ours', 'depth', '--no-ablation'])
    return evaluate(options(args)).results


def test_depth_is_the_best_method_on_the_office_photographs(ricoh):
    """At 1280x640 (measured with 4 groups: AKAZE median 1.84 / 5.52 px, P90 5.58 /
    18.34, seam RGB 11.3 / 12.9, CIEDE2000 5.3 / 6.0, depth / ours)."""
    depth, ours = ricoh['depth'], ricoh['ours']
    assert depth.akaze_summary[0] < 0.6 * ours.akaze_summary[0]
    assert depth.akaze_summary[1] < 0.6 * ours.akaze_summary[1]
    assert nan_median(depth.seam_rgb) < nan_median(ours.seam_rgb)
    assert nan_median(depth.ciede) < nan_median(ours.ciede)


def test_depth_tears_little_on_the_office_photographs(ricoh):
    """Tears (band pixels of a layer whose remap steps without an image edge): 2.70 % before the
    untear filter, 0.65 % with it, 0.11 % with the tear guard filling flat pixels, 0.011 % when the
    guard's later passes fill the textured pixels around the tears left too, 0.0065 % when its last
    passes reach twice as far, 0 when it tests the points the layer's fixed-point table holds (the
    bound allows about 5 band pixels a group); `ours`, whose radius bands only ramp, 0."""
    assert nan_median(ricoh['ours'].tears) == 0.0
    assert nan_median(ricoh['depth'].tears) < 0.00001
