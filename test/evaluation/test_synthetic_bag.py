"""`openpano synthetic-bag`: the synthetic scene through a camchain into a raw bag that replay reads."""

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from support import replay_bags as rb

from openpano_ros.cli.main import main
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.sim import Photometric, SceneConfig, load_or_render_sequence

TOPICS = ['/rig/a/image', '/rig/b/image', '/rig/c/image', '/rig/d/image']


def test_bag_holds_the_rendered_groups_cycled_on_the_camchain_topics(tmp_path):
    calib = rb.scaled_camchain(tmp_path / 'rig.yaml', TOPICS, factor=0.125)
    out = tmp_path / 'bag'
    assert main(['synthetic-bag', str(out), '--calib', str(calib), '--groups', '5', '--distinct', '2',
                 '--rate', '10', '--gains', '0.8', '1.2', '--noise', '0']) == 0
    rig = load_camchain(calib)
    truth = load_or_render_sequence(rig, SceneConfig(kind='far'), 2, Photometric(gains=(0.8, 1.2, 0.8, 1.2)),
                                    rate_hz=10.0)
    seen = {}
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert stamp == t and msg.encoding == 'bgr8'
            seen.setdefault(conn.topic, []).append((stamp, msg.data.reshape(msg.height, msg.width, 3)[..., ::-1]))
    assert sorted(seen) == sorted(TOPICS)
    for i, topic in enumerate(TOPICS):
        stamps = [s for s, _ in seen[topic]]
        assert np.diff(stamps).tolist() == [100_000_000] * 4
        for k, (_, image) in enumerate(seen[topic]):
            assert np.array_equal(image, truth[k % 2].images[i])


def test_the_command_line_defaults_to_the_options_defaults():
    from openpano_ros.cli.main import build_parser
    from openpano_ros.cli.typed import options_from
    from openpano_ros.evaluation.synthetic_bag import SyntheticBagOptions
    args = build_parser().parse_args(['synthetic-bag', 'out', '--calib', 'rig.yaml'])
    assert options_from(SyntheticBagOptions, args) == SyntheticBagOptions()
    args = build_parser().parse_args(['synthetic-bag', 'out', '--calib', 'rig.yaml', '--gains', '0.9', '1.1'])
    assert options_from(SyntheticBagOptions, args).gains == (0.9, 1.1)


def test_a_scene_kind_is_rendered_with_its_own_settings(tmp_path, monkeypatch):
    """low_flight flies at the scene library's height (scenes.scene_config), not SceneConfig's default."""
    from openpano_ros.evaluation import synthetic_bag
    from openpano_ros.sim.scenes import scene_config
    seen = []

    def capture(rig, config, *args, **kwargs):
        seen.append(config)
        raise RuntimeError('captured')
    monkeypatch.setattr(synthetic_bag, 'load_or_render_sequence', capture)
    calib = rb.scaled_camchain(tmp_path / 'rig.yaml', TOPICS, factor=0.125)
    with pytest.raises(RuntimeError, match='captured'):
        synthetic_bag.write_synthetic_bag(str(tmp_path / 'bag'), str(calib),
                                          synthetic_bag.SyntheticBagOptions(scene='low_flight'))
    assert seen == [scene_config('low_flight')] and seen[0] != SceneConfig(kind='low_flight')
