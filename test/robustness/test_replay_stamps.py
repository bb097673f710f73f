"""Replay of bags with bad stamps (issue 18, classes 1 and 2): future stamps do not stall the
output and descending stamps are counted, not lost silently; nothing usable -> a non-zero exit."""
import json

from support import replay_bags as rb

from openpano_ros.cli.main import main

TOPICS = [f'/pano/cam{i}/image_raw' for i in range(4)]
SMALL = ['--erp-size', '160', '80', '--no-progress', '--method', 'fixed_feather']


def _replay(tmp_path, records, name):
    bag = rb.write_records(tmp_path / f'{name}_in', records)
    calib = rb.scaled_camchain(tmp_path / 'chain.yaml', TOPICS)
    stats = tmp_path / f'{name}.json'
    rc = main(['replay', str(bag), '--calib', str(calib), '--out', str(tmp_path / f'{name}_out'),
               '--stats', str(stats), *SMALL])
    return rc, (json.loads(stats.read_text()) if stats.exists() else None)


def _message(topic, image, stamp, log_ns):
    return topic, rb.IMAGE, log_ns, rb.serialize(rb.image_msg(image, stamp), rb.IMAGE)


def test_future_stamps_on_one_camera_do_not_stall_the_replay(tmp_path, capsys):
    stamps = rb.stamps(40)
    images = rb.synthetic_images(2)
    records = rb.camera_records(TOPICS, stamps, images)
    # 15 frames of camera 1 stamped 1000 s ahead, recorded among the first groups
    records += [_message(TOPICS[1], images[0][1], stamps[k] + 1000 * 10**9, stamps[k] + 500) for k in range(15)]
    rc, stats = _replay(tmp_path, records, 'future')
    assert rc == 0
    assert stats['groups']['written'] == 40 and stats['groups']['implausible'] == 15
    assert '15 implausible stamps' in capsys.readouterr().out


def test_descending_stamps_are_put_in_order(tmp_path, capsys):
    """Each group stored older than the one before: grouped by stamp (issue 33 defect 9), nothing late."""
    stamps = rb.stamps(10)
    images = rb.synthetic_images(2)
    records = [_message(topic, images[k % 2][i], stamps[9 - k], stamps[k] + 1000 * i)  # each group older
               for k in range(10) for i, topic in enumerate(TOPICS)]
    rc, stats = _replay(tmp_path, records, 'descending')
    assert rc == 0 and stats['groups']['written'] == 10 and stats['groups']['late'] == 0
    assert stats['groups']['reorder_depth'] == 36  # the last group's 4 messages come after 36 later ones
    assert '10 ERPs from 10 groups (0 incomplete, 0 skipped, 0 late' in capsys.readouterr().out


def test_a_bag_without_one_complete_group_exits_non_zero(tmp_path, capsys):
    stamps = rb.stamps(3)
    images = rb.synthetic_images(2)
    records = rb.camera_records(TOPICS, stamps, images, skip={(k, 3) for k in range(3)})
    records.append(_message(TOPICS[3], images[0][3], stamps[0] + 7, stamps[0] + 7))  # never matches a group
    rc, _ = _replay(tmp_path, records, 'none')
    assert rc == 2
    assert 'no ERP written: 0 groups' in capsys.readouterr().err
