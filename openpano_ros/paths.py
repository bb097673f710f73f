"""Locating the package's data files (config/, calib/) installed or in the source tree.

Installed (colcon / ament_python): ``<prefix>/share/openpano_ros/{config,calib}``, found through
the ament index; a pip install into a virtual environment puts the same files under
``<sys.prefix>/share/openpano_ros``; a source checkout (editable install) has them next to the
package directory.
"""
from __future__ import annotations

import fcntl
import os
import re
import sys
import time
from pathlib import Path

PACKAGE = 'openpano_ros'
SOURCE_ROOT = Path(__file__).resolve().parents[1]
FASTDDS_PROFILE = 'fastdds_large_shm.xml'
DEFAULT_CALIB = 'openpano_rig.yaml'
PROFILE_ENV_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
SHM_DIR = Path('/dev/shm')  # where Fast DDS keeps its shared-memory segments on Linux
SEGMENT_MIN_AGE_S = 30.0  # a younger segment's owner may not hold its lock yet
SEGMENT_SIZE = re.compile(r'<segment_size>\s*(\d+)\s*</segment_size>')  # a profile's SHM transport


def _share_candidates() -> list[Path]:
    candidates = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            candidates.append(Path(get_package_share_directory(PACKAGE)))
        except (PackageNotFoundError, ValueError, LookupError, OSError):
            pass
    except ImportError:
        pass
    candidates.append(Path(sys.prefix) / 'share' / PACKAGE)
    candidates.append(SOURCE_ROOT)
    return candidates


def data_file(kind: str, name: str) -> Path:
    """``share/openpano_ros/<kind>/<name>`` of the first location that has it (else the source tree's)."""
    for root in _share_candidates():
        path = root / kind / name
        if path.is_file():
            return path
    return SOURCE_ROOT / kind / name


def default_calib() -> str:
    """The installed default camchain (the paper's rig)."""
    return str(data_file('calib', DEFAULT_CALIB))


def config_file(name: str) -> str:
    return str(data_file('config', name))


def fastdds_profile() -> str:
    return config_file(FASTDDS_PROFILE)


def use_large_shm_profile() -> str | None:
    """Point Fast DDS at the shipped large-SHM profile unless the user chose a profile file.

    Must run before ``rclpy.init``; returns the profile file in effect (None when the user's).
    """
    if any(os.environ.get(var) for var in PROFILE_ENV_VARS):
        return None
    path = fastdds_profile()
    if Path(path).is_file():
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = path
        return path
    return None


def dead_shm_segments(directory: Path = SHM_DIR, min_age_s: float = SEGMENT_MIN_AGE_S) -> list[Path]:
    """The Fast DDS shared-memory segments (``fastrtps_<id>``) whose owner has ended without closing
    them: killed, or gone through ``os._exit`` with its participant alive. The owner holds an
    exclusive lock on the segment's ``_el`` file while it lives, so a segment whose lock can be
    taken is dead; one younger than `min_age_s` is skipped (its owner may not have locked it yet).
    Ports (``fastrtps_port<N>``) are left out: Fast DDS reclaims them itself."""
    dead = []
    for lock in sorted(directory.glob('fastrtps_*_el')):
        if lock.name.startswith('fastrtps_port'):
            continue
        try:
            if time.time() - lock.stat().st_mtime < min_age_s:
                continue
            fd = os.open(lock, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            dead.append(lock.with_name(lock.name.removesuffix('_el')))
        except OSError:  # held: its owner lives
            pass
        finally:
            os.close(fd)
    return dead


def remove_dead_shm_segments(directory: Path = SHM_DIR, min_age_s: float = SEGMENT_MIN_AGE_S) -> tuple[int, int]:
    """Delete the `dead_shm_segments` and their lock files: nothing else frees them before a reboot,
    and the large-SHM profile's are 134 MB each. Returns (segments, bytes) removed; another user's
    files are left (the sticky /dev/shm refuses)."""
    removed = freed = 0
    for segment in dead_shm_segments(directory, min_age_s):
        try:
            size = segment.stat().st_size if segment.exists() else 0
            segment.unlink(missing_ok=True)
            segment.with_name(segment.name + '_el').unlink()
        except OSError:
            continue
        removed += 1
        freed += size
    return removed, freed


def shm_shortfall(directory: Path = SHM_DIR) -> str:
    """A warning when `directory` has less room than the shared-memory segment of the Fast DDS
    profile in effect (a container's default /dev/shm is 64 MB; the shipped profile's segment is
    128 MB): Fast DDS then falls back to UDP for every frame. '' when it fits, or when no profile
    with a segment size is set."""
    profile = next((os.environ[var] for var in PROFILE_ENV_VARS if os.environ.get(var)), '')
    try:
        sizes = [int(size) for size in SEGMENT_SIZE.findall(Path(profile).read_text())]
        stat = os.statvfs(directory)
    except (OSError, ValueError):
        return ''
    free = stat.f_bavail * stat.f_frsize
    if not sizes or free >= max(sizes):
        return ''
    return (f'{directory} has {free / 2**20:.0f} MiB free, less than the {max(sizes) / 2**20:.0f} MiB shared-memory '
            f'segment of the Fast DDS profile {profile}: Fast DDS falls back to UDP for the images (copies, losses). '
            'Give a container more (docker --shm-size=1g, or --ipc=host) or set FASTRTPS_DEFAULT_PROFILES_FILE to '
            'a profile with a smaller segment_size')
