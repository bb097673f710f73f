"""`openpano synthetic-bag`: a raw camera bag of the synthetic scene seen through any camchain, for
replay and benchmarks on a rig (model, resolution, topics, camera order) other than the built-in
one. `--distinct` groups are rendered (and cached) and cycled to `--groups`, stamped at `--rate`;
per-camera gains and sensor noise stand in for a real rig's exposure differences."""
from __future__ import annotations

from dataclasses import dataclass

from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.ros.bag_writer import BagWriter
from openpano_ros.ros.cdr import serialize_image
from openpano_ros.ros.topics import camera_topics
from openpano_ros.sim import Photometric, load_or_render_sequence
from openpano_ros.sim.scenes import scene_config

STAMP0_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True)
class SyntheticBagOptions:
    """What `write_synthetic_bag` writes (the `openpano synthetic-bag` flags)."""

    scene: str = 'far'
    groups: int = 200  # groups written
    distinct: int = 20  # distinct groups rendered (cycled)
    rate: float = 20.0  # group rate of the stamps (Hz)
    gains: tuple[float, ...] = (0.85, 1.15, 0.92, 1.1)  # per-camera exposure gains (cycled over the cameras)
    noise: float = 1.5  # sensor noise sigma (8-bit units)
    encoding: str = 'bgr8'
    storage: str = 'mcap'


def write_synthetic_bag(out: str, calib: str, options: SyntheticBagOptions = SyntheticBagOptions()) -> str:
    """Write the bag `out` (must not exist) of the synthetic scene through camchain `calib`; returns
    what was written (groups, image size, topics, gains)."""
    rig = load_camchain(calib)
    if options.groups < 1 or options.distinct < 1 or not options.rate > 0:
        raise ValueError('--groups and --distinct must be >= 1 and --rate > 0')
    gains = tuple(options.gains[i % len(options.gains)] for i in range(len(rig)))
    groups = load_or_render_sequence(rig, scene_config(options.scene), min(options.distinct, options.groups),
                                     Photometric(gains=gains, noise_sigma=options.noise), rate_hz=options.rate)
    topics = camera_topics(rig, ())
    writer = BagWriter(out, options.storage)
    try:
        handles = [writer.add_topic(topic, 'sensor_msgs/msg/Image') for topic in topics]
        for k in range(options.groups):
            stamp = STAMP0_NS + round(k * 1e9 / options.rate)
            for i, (handle, image) in enumerate(zip(handles, groups[k % len(groups)].images)):
                writer.write(handle, stamp, serialize_image(image, stamp, f'cam{i}', options.encoding))
    finally:
        writer.close()
    size = groups[0].images[0].shape
    return (f'{out}: {options.groups} groups ({len(groups)} distinct) of {len(rig)} x {size[1]}x{size[0]} '
            f'{options.encoding} on {", ".join(topics)}; gains {", ".join(f"{g:g}" for g in gains)}')
