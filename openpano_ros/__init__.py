"""openpano_ros: calibrated multi-fisheye ERP panoramas for ROS 2."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version('openpano_ros')  # set from package.xml by setup.py
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = 'unknown'
