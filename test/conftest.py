"""Test isolation (each pytest run gets its own ROS domain and stays on localhost) and the fixtures every
test folder shares: the default rig at half resolution and its 640x320 bank."""
import os

import pytest
from support.paths import CALIB

from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain

os.environ['ROS_DOMAIN_ID'] = str(1 + os.getpid() % 100)
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

HALF_GRID = ErpGrid(640, 320)


@pytest.fixture(scope='session')
def rig():
    """Modules that need another rig define their own `rig` fixture, which takes precedence."""
    return load_camchain(CALIB).scaled(0.5)


@pytest.fixture(scope='session')
def bank(rig):
    return ProjectionBank(rig, HALF_GRID)
