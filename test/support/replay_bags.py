"""Synthetic camera bags for the replay tests (rosbags writers; the scaled synthetic rig)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.paths import default_calib
from openpano_ros.ros import conversions
from openpano_ros.sim import SceneConfig, load_or_render_sequence

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
SCALE = 0.25
STAMP0 = 1_700_000_000_000_000_000
PERIOD_NS = 50_000_000  # 20 Hz
IMAGE, COMPRESSED = 'sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage'


def stamps(n: int, start: int = STAMP0) -> list[int]:
    return [start + k * PERIOD_NS for k in range(n)]


def scaled_camchain(path: Path, topics: list[str] | None = None, factor: float = SCALE) -> Path:
    """The installed rig's camchain at `factor` resolution (as Rig.scaled), with its own topics."""
    chain = yaml.safe_load(Path(default_calib()).read_text())
    for i in range(4):
        cam = chain[f'cam{i}']
        intr = [float(v) for v in cam['intrinsics']]
        intr[-4:-2] = [v * factor for v in intr[-4:-2]]
        intr[-2:] = [(v + 0.5) * factor - 0.5 for v in intr[-2:]]
        cam['intrinsics'] = intr
        cam['resolution'] = [round(v * factor) for v in cam['resolution']]
        if topics is not None:
            cam['rostopic'] = topics[i]
    path.write_text(yaml.safe_dump(chain, sort_keys=False))
    return path


def synthetic_images(n_distinct: int = 3) -> list[list[np.ndarray]]:
    """Camera images (uint8 RGB) of a few distinct synthetic groups of the scaled rig (disk-cached)."""
    rig = load_camchain(default_calib()).scaled(SCALE)
    return [g.images for g in load_or_render_sequence(rig, SceneConfig(kind='near'), n_distinct)]


def header(stamp_ns: int, frame_id: str):
    return T['std_msgs/msg/Header'](
        stamp=T['builtin_interfaces/msg/Time'](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id=frame_id)


def image_msg(image: np.ndarray, stamp_ns: int, frame_id: str = 'cam', encoding: str = 'rgb8'):
    pixels = conversions.encode_pixels(image, encoding)
    return T[IMAGE](header=header(stamp_ns, frame_id), height=pixels.shape[0], width=pixels.shape[1],
                    encoding=encoding, is_bigendian=0, step=int(pixels.strides[0]), data=pixels.reshape(-1))


def compressed_msg(image: np.ndarray, stamp_ns: int, frame_id: str = 'cam', fmt: str = 'jpeg'):
    if fmt == 'jpeg':
        data, name = conversions.encode_jpeg(image, 95), 'rgb8; jpeg compressed bgr8'
    else:
        data = cv2.imencode('.png', cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()
        name = 'rgb8; png compressed bgr8'
    return T[COMPRESSED](header=header(stamp_ns, frame_id), format=name, data=np.frombuffer(data, np.uint8))


def serialize(msg, msgtype: str) -> bytes:
    return bytes(TS.serialize_cdr(msg, msgtype))


def write_records(path: Path, records: list[tuple[str, str, int, bytes]], storage: str = 'mcap') -> Path:
    """records: (topic, msgtype, log time ns, CDR bytes), written in log-time order."""
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for topic, msgtype, log_ns, raw in sorted(records, key=lambda r: r[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
            writer.write(conns[topic], log_ns, raw)
    return path


def camera_records(topics: list[str], group_stamps: list[int], images: list[list[np.ndarray]], *,
                   kind: str = 'raw', encodings: list[str] | None = None, skip: set = frozenset(),
                   replace: dict | None = None) -> list[tuple[str, str, int, bytes]]:
    """One message per camera and stamp (group k uses images[k % len(images)]); camera i is logged
    i microseconds after the stamp. `skip`: {(k, i)} left out; `replace`: {(k, i): CDR bytes}."""
    records = []
    for k, stamp in enumerate(group_stamps):
        for i, topic in enumerate(topics):
            if (k, i) in skip:
                continue
            image = images[k % len(images)][i]
            if kind == 'raw':
                msgtype = IMAGE
                msg = image_msg(image, stamp, f'cam{i}', (encodings or ['rgb8'] * 4)[i])
            else:
                msgtype = COMPRESSED
                msg = compressed_msg(image, stamp, f'cam{i}', kind)
            raw = (replace or {}).get((k, i)) or serialize(msg, msgtype)
            records.append((topic, msgtype, stamp + 1000 * i, raw))
    return records
