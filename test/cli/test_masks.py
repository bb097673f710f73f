"""`openpano calib-check CAMCHAIN --masks-from BAG`: body masks from a bag of the synthetic rig-body
scene, written beside the camchain, refused over existing files and for a still recording; the printed
camchain lines load with the camchain loader, which then applies the masks."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from support import replay_bags as rb

from openpano_ros.cli.main import main
from openpano_ros.core.geometry.body_masks import field_of_view
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.ros.bag_writer import BagWriter
from openpano_ros.ros.cdr import serialize_image
from openpano_ros.sim import rig_body_sequence

PAIRS = 8
TOPICS = [f'/rig/cam{i}/image_raw' for i in range(4)]


def write_bag(path: Path, groups) -> Path:
    writer = BagWriter(path)
    try:
        handles = [writer.add_topic(topic, 'sensor_msgs/msg/Image') for topic in TOPICS]
        for group in groups:
            for i, (handle, image) in enumerate(zip(handles, group.images)):
                writer.write(handle, group.stamp_ns, serialize_image(image, group.stamp_ns, f'cam{i}', 'rgb8'))
    finally:
        writer.close()
    return path


def run(camchain: Path, bag: Path, *extra: str) -> int:
    return main(['calib-check', str(camchain), '--masks-from', str(bag), '--mask-pairs', str(PAIRS), *extra])


def test_masks_are_written_refused_over_existing_files_and_load(tmp_path, quarter_rig, capsys):
    sequence = rig_body_sequence(quarter_rig, 'low_flight', pairs=PAIRS)
    camchain = rb.scaled_camchain(tmp_path / 'camchain.yaml', TOPICS)
    bag = write_bag(tmp_path / 'flight', sequence.groups)
    assert run(camchain, bag) == 0
    out = capsys.readouterr().out
    for i, cam in enumerate(quarter_rig.cameras):
        mask = cv2.imread(str(tmp_path / f'cam{i}_mask.png'), cv2.IMREAD_GRAYSCALE)
        body, valid, truth = mask == 0, field_of_view(cam), sequence.truth[i]
        assert set(np.unique(mask)) == {0, 255}
        assert (body & truth).sum() >= 0.9 * truth.sum()
        assert (body & ~truth & valid).sum() <= 0.01 * (valid & ~truth).sum()
        share = float(out.split(f'  cam{i}: ')[1].split(' %')[0]) / 100
        assert share == pytest.approx((body & valid).sum() / valid.sum(), abs=0.001)

    before = (tmp_path / 'cam0_mask.png').read_bytes()
    (tmp_path / 'cam0_mask.png').write_bytes(b'kept')
    assert run(camchain, bag) == 2
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and 'cam0_mask.png exists; pass --force' in err
    assert (tmp_path / 'cam0_mask.png').read_bytes() == b'kept'
    assert run(camchain, bag, '--force') == 0
    assert (tmp_path / 'cam0_mask.png').read_bytes() == before

    lines = out.split('add the mask line under each camera):\n')[1]
    chain = yaml.safe_load(camchain.read_text())
    for name, entry in yaml.safe_load(lines).items():
        chain[name].update(entry)
    camchain.write_text(yaml.safe_dump(chain, sort_keys=False))
    masked = load_camchain(camchain)
    grid = ErpGrid(320, 160)
    plain, applied = ProjectionBank(quarter_rig, grid, radii=(30.0,)), ProjectionBank(masked, grid, radii=(30.0,))
    for i, cam in enumerate(masked.cameras):
        assert np.array_equal(cam.mask, cv2.imread(str(tmp_path / f'cam{i}_mask.png'), cv2.IMREAD_GRAYSCALE) > 0)
        body = (~cam.mask).astype(np.float32)  # the weight the ERP gives each camera's body pixels
        seen = [(bank.base(i).warp(body) * bank.base(i).weight).sum() for bank in (plain, applied)]
        assert seen[0] > 50 and seen[1] <= 0.02 * seen[0], (cam.name, seen)


def test_a_still_recording_is_refused_and_nothing_written(tmp_path, quarter_rig, capsys):
    sequence = rig_body_sequence(quarter_rig, 'low_flight', pairs=PAIRS, still=True)
    camchain = rb.scaled_camchain(tmp_path / 'camchain.yaml', TOPICS)
    assert run(camchain, write_bag(tmp_path / 'hover', sequence.groups)) == 2
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and 'cam0: the recording does not move enough' in err and 'hover' in err
    assert not list(tmp_path.glob('*_mask.png'))


def test_a_bag_without_the_topics_is_one_line(tmp_path, quarter_rig, capsys):
    sequence = rig_body_sequence(quarter_rig, 'low_flight', pairs=PAIRS, still=True)
    camchain = rb.scaled_camchain(tmp_path / 'camchain.yaml', [f'/other/cam{i}' for i in range(4)])
    assert run(camchain, write_bag(tmp_path / 'bag', sequence.groups)) == 2
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and '/other/cam0' in err


def test_an_upside_down_camera_gets_its_mask_in_the_calibrated_orientation(tmp_path, quarter_rig, capsys):
    sequence = rig_body_sequence(quarter_rig, 'low_flight', pairs=PAIRS)
    for group in sequence.groups:  # cam1's driver delivers its images turned by 180 degrees
        group.images[1] = np.ascontiguousarray(group.images[1][::-1, ::-1])
    camchain = rb.scaled_camchain(tmp_path / 'camchain.yaml', TOPICS)
    chain = yaml.safe_load(camchain.read_text())
    chain['cam1']['upside_down'] = True
    camchain.write_text(yaml.safe_dump(chain, sort_keys=False))
    assert run(camchain, write_bag(tmp_path / 'flight', sequence.groups)) == 0
    body = cv2.imread(str(tmp_path / 'cam1_mask.png'), cv2.IMREAD_GRAYSCALE) == 0
    truth, valid = sequence.truth[1], field_of_view(quarter_rig.cameras[1])
    assert (body & truth).sum() >= 0.9 * truth.sum()
    assert (body & ~truth & valid).sum() <= 0.01 * (valid & ~truth).sum()
