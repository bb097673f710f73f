"""Dataset export of a replay (``openpano replay ... --export DIR``), the released field-dataset shape.

Per sequence (one input bag) ``DIR/<sequence>/``::

    erp/<stamp_ns>.png            one ERP per complete group, named by the group's source stamp (ns)
    raw/cam<i>/<stamp_ns>.png     the decoded camera views (``--export-raw``)
    nav.csv                       navigation state per group (``--mavlink``; columns of ``openpano associate``)
    pano.mp4, pano.csv, pano.gpx  the 360-degree video, its frames' navigation, the fixes (``--video``, bare)
    calib/<camchain>.yaml         a copy of the calibration used
    manifest.json                 source bag, method, parameters, software version, counts, stamps
    stats.json                    the replay statistics (rates, drops, latency, cost)

``.jpg`` instead of ``.png`` with ``--image-format jpg``.
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

MANIFEST_FORMAT = 'openpano_dataset/1'
IMAGE_FORMATS = ('png', 'jpg')


def stamp_name(stamp_ns: int, fmt: str = 'png') -> str:
    """File name of a stamp: the stamp in ns, zero-padded to 19 digits (sorts by time)."""
    return f'{int(stamp_ns):019d}.{fmt}'


def write_image(path: Path, image: np.ndarray, fmt: str = 'png', quality: int = 90) -> None:
    """RGB (or mono) uint8 image -> PNG / JPEG file, written through a temporary name."""
    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == 'jpg' else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buffer = cv2.imencode(f'.{fmt}', bgr, params)
    if not ok:
        raise OSError(f'{path}: cannot encode {fmt}')
    tmp = path.with_name(f'.{path.name}.tmp')
    tmp.write_bytes(buffer.tobytes())
    os.replace(tmp, path)


def software_info() -> dict:
    import rosbags

    from openpano_ros import __version__
    try:
        from importlib.metadata import version
        rosbags_version = version('rosbags')
    except Exception:  # pragma: no cover - metadata missing
        rosbags_version = getattr(rosbags, '__version__', 'unknown')
    return {'name': 'openpano_ros', 'version': __version__, 'python': platform.python_version(),
            'numpy': np.__version__, 'opencv': cv2.__version__, 'rosbags': rosbags_version,
            'platform': platform.platform()}


def bag_info(bag: Path) -> dict:
    """Path, storage and size of a bag."""
    bag = Path(bag)
    if bag.is_file():
        storage, size = ('mcap' if bag.suffix == '.mcap' else 'ros1'), bag.stat().st_size
    else:
        files = [p for p in bag.iterdir() if p.is_file()]
        size = sum(p.stat().st_size for p in files)
        storage = ('mcap' if any(p.suffix == '.mcap' for p in files) else
                   'sqlite3' if any(p.suffix == '.db3' for p in files) else 'unknown')
    return {'path': str(bag.resolve()), 'name': bag.name, 'storage': storage, 'size_bytes': size}


class DatasetExporter:
    """Writes one sequence of the dataset layout (see the module doc)."""

    def __init__(self, root: str | Path, sequence: str, calib: str | Path, *, raw: bool = False,
                 fmt: str = 'png', quality: int = 90) -> None:
        if fmt not in IMAGE_FORMATS:
            raise ValueError(f'image format must be one of {IMAGE_FORMATS}, got {fmt!r}')
        self.dir = Path(root) / sequence
        self.sequence, self.raw, self.fmt, self.quality = sequence, raw, fmt, quality
        self.erp_dir = self.dir / 'erp'
        self.erp_dir.mkdir(parents=True, exist_ok=True)
        calib_dir = self.dir / 'calib'
        calib_dir.mkdir(exist_ok=True)
        self.calib_copy = calib_dir / Path(calib).name
        shutil.copyfile(calib, self.calib_copy)
        self.erp_count = self.raw_count = 0
        self.first_stamp: int | None = None
        self.last_stamp: int | None = None
        self._raw_dirs: list[Path] = []

    def write(self, stamp_ns: int, erp: np.ndarray, images=None) -> None:
        write_image(self.erp_dir / stamp_name(stamp_ns, self.fmt), erp, self.fmt, self.quality)
        self.erp_count += 1
        self.first_stamp = stamp_ns if self.first_stamp is None else min(self.first_stamp, stamp_ns)
        self.last_stamp = stamp_ns if self.last_stamp is None else max(self.last_stamp, stamp_ns)
        if self.raw and images is not None:
            while len(self._raw_dirs) < len(images):
                folder = self.dir / 'raw' / f'cam{len(self._raw_dirs)}'
                folder.mkdir(parents=True, exist_ok=True)
                self._raw_dirs.append(folder)
            for folder, image in zip(self._raw_dirs, images):
                write_image(folder / stamp_name(stamp_ns, self.fmt), image, self.fmt, self.quality)
            self.raw_count += 1

    @property
    def nav_path(self) -> Path:
        return self.dir / 'nav.csv'

    def finish(self, *, bag: Path, method: str, parameters: dict, counts: dict, stats: dict,
               nav_rows: int | None, interrupted: bool, files_extra: dict | None = None) -> Path:
        """Write stats.json and manifest.json; returns the manifest path. `files_extra`: more files of
        the sequence (name -> path in the sequence folder, e.g. the video)."""
        dump_json(self.dir / 'stats.json', stats)
        files = {'erp': f'erp/{{stamp_ns}}.{self.fmt}', 'calibration': str(self.calib_copy.relative_to(self.dir)),
                 'stats': 'stats.json', **(files_extra or {})}
        if self.raw:
            files['raw'] = f'raw/cam{{i}}/{{stamp_ns}}.{self.fmt}'
        if nav_rows is not None:
            files['navigation'] = 'nav.csv'
        manifest = {
            'format': MANIFEST_FORMAT,
            'sequence': self.sequence,
            'created_utc': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime()),
            'source_bag': bag_info(bag),
            'method': method,
            'parameters': parameters,
            'software': software_info(),
            'command': ' '.join(sys.argv),
            'files': files,
            'counts': {**counts, 'erp_files': self.erp_count, 'raw_groups': self.raw_count,
                       'nav_rows': nav_rows},
            'stamps_ns': {'first': self.first_stamp, 'last': self.last_stamp},
            'interrupted': interrupted,
        }
        path = self.dir / 'manifest.json'
        dump_json(path, manifest)
        return path


def dump_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f'.{path.name}.tmp')
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=_json_default) + '\n')
    os.replace(tmp, path)


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.ndarray, tuple, set)):
        return list(value.tolist() if isinstance(value, np.ndarray) else value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f'{type(value).__name__} is not JSON serializable')
