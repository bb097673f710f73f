"""Image-group sources of the camera_group node (ROS-free): synthetic rig, folder, V4L2 devices, bag.

A source yields `core.pipeline.group.Group`s: one uint8 RGB (or mono) image per camera and a
stamp. `stamp_ns` None means "stamp at publish time" (the node uses its clock); sources with a
capture time (V4L2, bag, folders with ns file names) set it; `index` is the source's running index.
"""
from __future__ import annotations

import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.navigation.rig_poses import Mounting
from openpano_ros.core.pipeline.group import Group

LOG = logging.getLogger(__name__)
IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.ppm', '.pgm')
_CAM_FILE = re.compile(r'^(?P<key>.*?)[_\-.]?cam(?P<cam>\d+)$', re.IGNORECASE)


class Source:
    """Iterable of groups; `close()` releases devices."""

    description = ''

    def __iter__(self) -> Iterator[Group]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def counters(self) -> dict[str, int]:
        """What the source lost or rejected so far, by name (camera_group's /diagnostics)."""
        return {}


# ---------------------------------------------------------------- synthetic

class SyntheticSource(Source):
    """The built-in synthetic rig: a cached pre-rendered sequence (rendered on first use), looped."""

    def __init__(self, rig: Rig, scene: str = 'near', n_groups: int = 8, loop: bool = True,
                 cache_dir: str | None = None, photometric: str = 'field', seed: int = 0,
                 progress: Callable[[str], None] | None = None) -> None:
        from openpano_ros import sim as synthetic
        from openpano_ros.sim import scenes
        if n_groups < 1:
            raise ValueError(f'synthetic_groups must be >= 1, got {n_groups}')
        photo = synthetic.PHOTOMETRY.get(photometric)
        if photo is None:
            raise ValueError(f"synthetic_photometric must be 'field' or 'none', got {photometric!r}")
        config = scenes.scene_config(scene, seed)
        root = cache_dir or synthetic.default_cache_dir()
        folder = Path(root) / synthetic.sequence_key(rig, config, photo, None)
        cached = sum(all((folder / f'{k:05d}_cam{i}.png').exists() for i in range(len(rig)))
                     for k in range(n_groups))
        if progress and cached < n_groups:
            progress(f'rendering {n_groups - cached} synthetic groups of {len(rig)} x '
                     f'{rig.cameras[0].width}x{rig.cameras[0].height} into {folder} (first run only)')
        start = time.monotonic()
        groups = synthetic.load_or_render_sequence(rig, config, n_groups, photo, None, cache_dir)
        if progress and cached < n_groups:
            progress(f'rendered in {time.monotonic() - start:.1f} s')
        self.images = [[np.ascontiguousarray(im) for im in g.images] for g in groups]
        self.poses = [g.pose for g in groups]  # the rig's true trajectory, looped with the images
        self.loop = loop
        self.description = f'synthetic {scene} scene, {n_groups} cached groups{" looped" if loop else ""}'

    def __iter__(self) -> Iterator[Group]:
        index = 0
        while True:
            for images, pose in zip(self.images, self.poses):
                yield Group(None, images, index=index, pose=pose)
                index += 1
            if not self.loop:
                return


# ---------------------------------------------------------------- folder

def folder_groups(folder: str | Path, n_cameras: int) -> list[tuple[str, list[Path]]]:
    """File sets of a folder, sorted by key: subfolders cam0..camN-1 with equal file names, or
    files named `<key>_cam<i>.<ext>` (also `<key>cam<i>`, `<key>-cam<i>`). Incomplete sets are skipped."""
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f'image folder not found: {root}')
    sets: dict[str, dict[int, Path]] = {}
    subdirs = [root / f'cam{i}' for i in range(n_cameras)]
    if all(d.is_dir() for d in subdirs):
        for i, d in enumerate(subdirs):
            for path in d.iterdir():
                if path.suffix.lower() in IMAGE_SUFFIXES:
                    sets.setdefault(path.stem, {})[i] = path
    else:
        for path in root.iterdir():
            match = _CAM_FILE.match(path.stem) if path.suffix.lower() in IMAGE_SUFFIXES else None
            if match and int(match['cam']) < n_cameras:
                sets.setdefault(match['key'], {})[int(match['cam'])] = path
    complete = [(key, [files[i] for i in range(n_cameras)]) for key, files in sets.items()
                if len(files) == n_cameras]
    if not complete:
        raise ValueError(f'{root}: no complete set of {n_cameras} camera images (expected cam0..cam{n_cameras - 1} '
                         f'subfolders or files named <key>_cam<i>.png)')
    skipped = len(sets) - len(complete)
    if skipped:
        LOG.warning('%s: %d incomplete file sets skipped', root, skipped)

    def order(item):
        key = item[0]
        return (0, int(key), key) if key.isdigit() else (1, 0, key)
    return sorted(complete, key=order)


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f'cannot read image {path}')
    if image.dtype != np.uint8:
        raise ValueError(f'{path}: {image.dtype} images are not supported (8-bit only)')
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)


class FolderSource(Source):
    """One group per file set; file keys that are integers >= 1e15 are taken as ns stamps."""

    def __init__(self, folder: str | Path, n_cameras: int, loop: bool = True, preload: bool = True) -> None:
        self.sets = folder_groups(folder, n_cameras)
        self.loop = loop
        self._cache: list[list[np.ndarray]] | None = None
        if preload and len(self.sets) <= 64:
            self._cache = [[read_image(p) for p in files] for _, files in self.sets]
        self.description = f'folder {folder}: {len(self.sets)} groups'

    def __iter__(self) -> Iterator[Group]:
        index, lap = 0, 0
        while True:
            for k, (key, files) in enumerate(self.sets):
                images = self._cache[k] if self._cache is not None else [read_image(p) for p in files]
                # file stamps only on the first lap (later laps would repeat them)
                stamp = int(key) if key.isdigit() and int(key) >= 10**15 and lap == 0 else None
                yield Group(stamp, images, index=index)
                index += 1
            lap += 1
            if not self.loop:
                return


# ---------------------------------------------------------------- V4L2

class TriggerGrouper:
    """Groups per-device frames of hardware-triggered cameras by capture time.

    Frames of one trigger are captured within `max_spread_s` of each other. While every device has
    a frame waiting: if the oldest waiting frames are within the spread they form a group (stamp =
    the earliest capture time); otherwise the oldest frame can no longer be matched and is dropped
    (`dropped_frames`; `dropped_groups` counts the triggers lost that way).
    """

    def __init__(self, n_devices: int, max_spread_s: float = 0.005, depth: int = 4) -> None:
        self.n, self.max_spread_ns = n_devices, int(max_spread_s * 1e9)
        self.queues: list[deque] = [deque(maxlen=depth) for _ in range(n_devices)]
        self.dropped_frames = 0
        self.dropped_groups = 0
        self.groups = 0
        self.lock = threading.Lock()

    def add(self, device: int, capture_ns: int, image: np.ndarray) -> list[Group]:
        out = []
        with self.lock:
            queue = self.queues[device]
            if len(queue) == queue.maxlen:
                self.dropped_frames += 1
            queue.append((int(capture_ns), image))
            while all(self.queues):
                times = [q[0][0] for q in self.queues]
                if max(times) - min(times) <= self.max_spread_ns:
                    images = [q.popleft()[1] for q in self.queues]
                    out.append(Group(min(times), images, index=self.groups))
                    self.groups += 1
                else:
                    oldest = int(np.argmin(times))
                    self.queues[oldest].popleft()
                    self.dropped_frames += 1
                    self.dropped_groups += 1
        return out


class V4L2Source(Source):
    """Four V4L2/UVC devices through OpenCV, one capture thread each (hardware-triggered)."""

    def __init__(self, devices: list[str], rig: Rig, max_spread_s: float = 0.005,
                 fourcc: str = '', clock: Callable[[], int] = time.time_ns) -> None:
        if len(devices) != len(rig):
            raise ValueError(f'{len(devices)} devices for a rig of {len(rig)} cameras')
        self.grouper = TriggerGrouper(len(devices), max_spread_s)
        self.clock = clock
        self.captures = []
        for dev, cam in zip(devices, rig.cameras):
            target = int(dev) if str(dev).isdigit() else str(dev)
            cap = cv2.VideoCapture(target, cv2.CAP_V4L2)
            if not cap.isOpened():
                self.close()
                raise ValueError(f'cannot open video device {dev} for {cam.name}')
            if fourcc:
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cam.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cam.height)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 2)
            self.captures.append(cap)
        self._groups: deque[Group] = deque(maxlen=4)
        self._ready = threading.Condition()
        self._stop = threading.Event()
        self.errors: list[str] = []
        self._threads = [threading.Thread(target=self._capture, args=(i,), daemon=True, name=f'v4l2-{i}')
                         for i in range(len(self.captures))]
        for t in self._threads:
            t.start()
        self.description = f'V4L2 devices {", ".join(map(str, devices))}'

    def _capture(self, i: int) -> None:
        cap = self.captures[i]
        while not self._stop.is_set():
            if not cap.grab():
                self.errors.append(f'device {i}: grab failed')
                time.sleep(0.05)
                continue
            capture_ns = self.clock()
            ok, frame = cap.retrieve()
            if not ok:
                continue
            image = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            for group in self.grouper.add(i, capture_ns, image):
                with self._ready:
                    self._groups.append(group)
                    self._ready.notify()

    def __iter__(self) -> Iterator[Group]:
        while not self._stop.is_set():
            with self._ready:
                if not self._ready.wait_for(lambda: self._groups or self._stop.is_set(), 0.5):
                    continue
                if self._groups:
                    group = self._groups.popleft()
                else:
                    continue
            yield group

    def counters(self) -> dict[str, int]:
        return {'dropped_groups': self.grouper.dropped_groups, 'dropped_frames': self.grouper.dropped_frames}

    def close(self) -> None:
        self._stop.set()
        with self._ready:
            self._ready.notify_all()
        for t in getattr(self, '_threads', []):
            t.join(timeout=1.0)
        for cap in self.captures:
            cap.release()


# ---------------------------------------------------------------- bag

class BagSource(Source):
    """Image groups of a ROS 2 / ROS 1 bag (rosbags), grouped by identical header stamp, in order;
    with `pose_topic`, each with the rig's pose from the bag's PoseStamped there (nav_bridge's)."""

    def __init__(self, bag: str | Path, topics: list[str], loop: bool = False, max_pending: int = 32,
                 pose_topic: str = '') -> None:
        from rosbags.highlevel import AnyReader  # noqa: F401  (fail early when missing)

        from openpano_ros.ros.bag_io import read_pose_track
        if not Path(bag).exists():
            raise FileNotFoundError(f'bag not found: {bag}')
        self.bag, self.topics, self.loop, self.max_pending = Path(bag), list(topics), loop, max_pending
        self.poses, self.poses_rejected = read_pose_track(bag, pose_topic, Mounting())
        self.incomplete = 0
        self.bad = 0
        self.description = f'bag {bag}: topics {", ".join(topics)}'

    def counters(self) -> dict[str, int]:
        return {'poses_rejected': self.poses_rejected, 'bag_incomplete': self.incomplete, 'bag_bad': self.bad}

    def _one_pass(self) -> Iterator[Group]:
        from openpano_ros.ros.bag_io import open_bag
        from openpano_ros.ros.conversions import decode_compressed, image_from_fields, stamp_ns
        with open_bag(self.bag) as reader:  # a torn recording is read up to its last complete message
            conns = [c for c in reader.connections if c.topic in self.topics]
            missing = sorted(set(self.topics) - {c.topic for c in conns})
            if missing:
                raise ValueError(f'bag {self.bag} lacks the camera topics {missing}')
            column = {t: i for i, t in enumerate(self.topics)}
            pending: dict[int, dict[int, np.ndarray]] = {}
            index = 0
            for conn, _, raw in reader.messages(conns):
                msg: Any = reader.deserialize(raw, conn.msgtype)  # rosbags: an Image or a CompressedImage
                try:
                    if conn.msgtype.endswith('CompressedImage'):
                        image = decode_compressed(msg.format, msg.data)
                    else:
                        image = image_from_fields(msg.encoding, msg.height, msg.width, msg.step, msg.data)
                except ValueError as exc:
                    self.bad += 1
                    LOG.error('bag %s, %s: %s', self.bag, conn.topic, exc)
                    continue
                stamp = stamp_ns(msg)
                pending.setdefault(stamp, {})[column[conn.topic]] = np.array(image)
                if len(pending[stamp]) == len(self.topics):
                    for old in [s for s in pending if s < stamp]:
                        del pending[old]
                        self.incomplete += 1
                    images = pending.pop(stamp)
                    yield Group(stamp, [images[i] for i in range(len(self.topics))], index=index,
                                pose=self.poses.at(stamp))
                    index += 1
                while len(pending) > self.max_pending:
                    del pending[min(pending)]
                    self.incomplete += 1
            self.incomplete += len(pending)

    def __iter__(self) -> Iterator[Group]:
        lap = 0
        while True:
            for group in self._one_pass():
                if lap:  # repeated bag stamps would be stale: stamp at publish time
                    group.stamp_ns = None
                yield group
            lap += 1
            if not self.loop:
                return
