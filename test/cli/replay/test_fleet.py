"""A folder of bags at fleet scale: `--engine ray` (a local Ray instance of 2 CPUs) against `--engine local`,
a damaged bag, job records and `--resume`."""
import json
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from support import replay_bags as rb

from openpano_ros.cli.main import main
from openpano_ros.cli.replay import fleet

TOPICS = [f'/pano/cam{i}/image_raw' for i in range(4)]
COMMON = ['--method', 'fixed_feather', '--erp-size', '320', '160', '--no-progress']


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp('fleet')
    images = rb.synthetic_images(3)
    bags = root / 'bags'
    bags.mkdir()
    rb.write_records(bags / 'a', rb.camera_records(TOPICS, rb.stamps(3), images))
    rb.write_records(bags / 'b', rb.camera_records(TOPICS, rb.stamps(4, start=rb.STAMP0 + 10**9), images))
    damaged = rb.write_records(bags / 'c', rb.camera_records(TOPICS, rb.stamps(3), images))
    storage = next(damaged.glob('*.mcap'))
    storage.write_bytes(b'\x89MCAP0\r\n' + bytes(range(256)) * 4)  # the magic, then garbage
    return {'root': root, 'bags': bags, 'chain': rb.scaled_camchain(root / 'chain.yaml', TOPICS)}


def erp_messages(bag: Path) -> list[tuple]:
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        return [(conn.topic, t, bytes(raw)) for conn, t, raw in reader.messages()]


def run(folder, tmp, *extra):
    return main(['replay', str(folder['bags']), '--calib', str(folder['chain']), '--out', str(tmp / 'out'),
                 '--png-dir', str(tmp / 'png'), '--stats', str(tmp / 'summary.json'), *COMMON, *extra])


def test_ray_engine_matches_local_reports_the_damaged_bag_and_resumes(folder, tmp_path, capsys):
    pytest.importorskip('ray')
    local, ray = tmp_path / 'local', tmp_path / 'ray'
    assert run(folder, local, '--jobs', '2') == 2
    assert run(folder, ray, '--engine', 'ray', '--ray-cpus', '2', '--task-cpus', '1') == 2
    out = capsys.readouterr()
    assert '1 of 3 bags failed' in out.err
    assert 'c: error: bag ' in out.out and 'a: ok' in out.out and 'b: ok' in out.out
    for name, count in (('a', 3), ('b', 4)):  # the same outputs, message for message and file for file
        messages = erp_messages(ray / 'out' / name)
        assert len(messages) == count and messages == erp_messages(local / 'out' / name)
        pngs = sorted((ray / 'png' / name).iterdir())
        assert len(pngs) == count
        assert [p.read_bytes() for p in pngs] == [(local / 'png' / name / p.name).read_bytes() for p in pngs]
    summary = json.loads((ray / 'summary.json').read_text())
    assert summary['engine'] == 'ray'
    by_bag = {Path(b['bag']).name: b for b in summary['bags']}
    assert by_bag['a']['rc'] == by_bag['b']['rc'] == 0 and by_bag['c']['rc'] == 2
    assert 'not found' in by_bag['c']['error']
    records = {name: json.loads((ray / 'out' / f'{name}.job.json').read_text()) for name in 'abc'}
    assert [records[n]['status'] for n in 'abc'] == ['complete', 'complete', 'failed']
    assert records['a']['engine'] == 'ray' and records['a']['erp_written'] == 3
    # a second run with --resume: nothing to do, no Ray instance started, nothing rewritten
    stamp = (ray / 'out' / 'a.job.json').stat().st_mtime_ns
    assert run(folder, ray, '--engine', 'ray', '--ray-cpus', '2', '--task-cpus', '1', '--resume') == 2
    out = capsys.readouterr()
    assert 'nothing to do (3 skipped)' in out.out and 'skip a: complete' in out.out
    assert 'skip c: failed before' in out.out and '--retry-failed' in out.err
    summary = json.loads((ray / 'summary.json').read_text())
    assert summary['bags'] == [] and len(summary['skipped']) == 3
    assert (ray / 'out' / 'a.job.json').stat().st_mtime_ns == stamp


def test_resume_replays_an_unfinished_bag_after_removing_what_it_left(folder, tmp_path):
    local = tmp_path / 'local'
    assert run(folder, local, '--jobs', '2') == 2
    record_path = local / 'out' / 'b.job.json'
    record = json.loads(record_path.read_text())
    record['status'] = 'running'  # as a run that was killed leaves it
    record_path.write_text(json.dumps(record))
    (local / 'png' / 'b' / 'stray.png').write_bytes(b'left by the killed run')
    before = erp_messages(local / 'out' / 'b')
    assert run(folder, local, '--resume', '--retry-failed') == 2  # b again, c again (fails again), a skipped
    summary = json.loads((local / 'summary.json').read_text())
    assert sorted(Path(b['bag']).name for b in summary['bags']) == ['b', 'c']
    assert [Path(s['bag']).name for s in summary['skipped']] == ['a']
    assert erp_messages(local / 'out' / 'b') == before
    assert not (local / 'png' / 'b' / 'stray.png').exists()
    assert json.loads(record_path.read_text())['status'] == 'complete'


def test_task_memory_is_the_stitcher_model_plus_the_replay(folder):
    """A task declares the stitcher's memory model plus the replay's process, queues and encoder: more for a
    larger ERP, larger cameras, method depth (two job processes with their banks) and a video."""
    from openpano_ros.core.pipeline import memory_model
    from openpano_ros.core.pipeline.assembly import load_rig
    from openpano_ros.core.pipeline.settings import resolve
    from openpano_ros.paths import default_calib

    def estimate(calib, **overrides):
        settings = resolve({'calib': str(calib), 'method': 'ours', **overrides}, 'test')
        rig = load_rig(settings)[1]
        return settings, rig, fleet.memory_estimate_mb(settings, rig)

    settings, rig, small = estimate(folder['chain'])
    stitcher = memory_model.estimate_for(settings, rig).total / memory_model.MIB
    assert small > fleet.MARGIN * (fleet.PROCESS_BASE_MIB + stitcher)
    _, _, full = estimate(default_calib())
    assert full > small and estimate(folder['chain'], erp_width=640, erp_height=320)[2] < small
    assert estimate(folder['chain'], method='depth')[2] > small
    assert fleet.memory_estimate_mb(settings, rig, video=True) > small
    assert 800 < full < 4000  # 4 x 1280x1088 at 1280x640 (1055 MiB measured with --video, docs/benchmarks.md)
