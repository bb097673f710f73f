"""Shared fixtures of the core tests: the default rig at half resolution and its 640x320 bank."""
from pathlib import Path

import pytest

from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain

CALIB = Path(__file__).resolve().parents[2] / 'calib' / 'openpano_rig.yaml'
HALF_GRID = ErpGrid(640, 320)


@pytest.fixture(scope='session')
def rig():
    """Modules that need another rig define their own `rig` fixture, which takes precedence."""
    return load_camchain(CALIB).scaled(0.5)


@pytest.fixture(scope='session')
def bank(rig):
    return ProjectionBank(rig, HALF_GRID)
