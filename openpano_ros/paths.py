"""Locating the package's data files (config/, calib/) installed or in the source tree.

Installed (colcon / ament_python): ``<prefix>/share/openpano_ros/{config,calib}``, found through
the ament index; a pip install into a virtual environment puts the same files under
``<sys.prefix>/share/openpano_ros``; a source checkout (editable install) has them next to the
package directory.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = 'openpano_ros'
SOURCE_ROOT = Path(__file__).resolve().parents[1]
FASTDDS_PROFILE = 'fastdds_large_shm.xml'
DEFAULT_CALIB = 'openpano_rig.yaml'
PROFILE_ENV_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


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
