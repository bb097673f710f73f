"""Camera topic names: one rule for the node that publishes a rig's images and every node or tool that reads them.

camera_group publishes on `camera_topics(rig, ...)`, the stitcher subscribes to the same list, so two
nodes started with the same camchain (and the same `image_topics` override, if any) always connect.
CameraInfo sits beside each image topic (the image_transport convention), JPEG under `<image>/compressed`.

Default names are relative (`pano/cam0/image_raw`): a node resolves them in its namespace, so
`__ns:=/drone1` or a launch PushRosNamespace moves them to `/drone1/pano/...`; an absolute name (a
camchain `rostopic`, a parameter) stays where it is. A bag has no namespace: its topics are the names
as a node in the root namespace resolves them (`root_name`, the default of `camera_topics`).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.geometry.topic_names import topic_name_problem

DEFAULT_PREFIX = 'pano'
IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')


def root_name(topic: str) -> str:
    """The name a node in the root namespace gives `topic`: `pano/erp` -> `/pano/erp`."""
    return topic if topic.startswith('/') else f'/{topic}'


def camera_topics(rig: Rig, override: Sequence[str] = (), prefix: str = DEFAULT_PREFIX,
                  in_root: bool = True) -> list[str]:
    """Image topic of each camera, in camera order: `override` when given (one per camera), else the
    camchain's `rostopic` of the camera, else `<prefix>/cam{i}/image_raw`; resolved in the root
    namespace (a bag's names) unless `in_root` is False (a node resolves them in its namespace)."""
    where = rig.source or 'camchain'
    if override:
        topics = [str(t) for t in override]
        if len(topics) != len(rig):
            raise ValueError(f'{len(topics)} image topics {topics} for the {len(rig)} cameras of {where}')
    else:
        base = prefix.rstrip('/')
        topics = [cam.rostopic or f'{base}/cam{i}/image_raw' for i, cam in enumerate(rig.cameras)]
    for i, topic in enumerate(topics):
        if (problem := topic_name_problem(topic)) is not None:  # the ROS 2 rules, as rclpy applies them
            raise ValueError(f"{f'image_topics[{i}]' if override else f'{where}: cam{i}'}: {problem}")
    repeated = sorted({t for t in topics if topics.count(t) > 1})
    if repeated:
        raise ValueError(f'{where}: several cameras on the image topic(s) {repeated}')
    return [root_name(t) for t in topics] if in_root else topics


def camera_info_topic(image_topic: str) -> str:
    """The CameraInfo topic beside an image topic: `/ns/cam/image_raw` -> `/ns/cam/camera_info`."""
    head, slash, _ = image_topic.rpartition('/')
    return f'{head}{slash}camera_info'


def waiting_for_images(wanted: Sequence[str], graph: Iterable[tuple[str, str, int]], seconds: float) -> str:
    """One log line for a node that has had no image on any of `wanted` for `seconds`: the topics it
    waits on and the image topics that have publishers, from `graph` = (topic, type, publisher count)."""
    published = sorted(f'{topic} ({msg_type.rsplit("/", 1)[-1]}, {count} publisher{"s" if count > 1 else ""})'
                       for topic, msg_type, count in graph if msg_type in IMAGE_TYPES and count > 0)
    return (f'no image for {seconds:g} s on any of {", ".join(wanted)}; image topics with publishers: '
            f'{", ".join(published) or "none"} (set image_topics, or the camchain rostopic entries, to match)')
