"""Test isolation (each pytest run gets its own ROS domain and stays on localhost) and the fixtures the test
folders share, one definition each: the built-in rig at half and at quarter resolution with their banks, the
small rig of the node tests (a scaled camchain and its cached synthetic groups) and a bag-writing rig."""
import os

import pytest
from support import replay_bags as rb
from support.paths import CALIB

from openpano_ros import sim
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain

os.environ['ROS_DOMAIN_ID'] = str(1 + os.getpid() % 100)
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

HALF_GRID = ErpGrid(640, 320)
QUARTER_GRID = ErpGrid(320, 160)
SMALL_GROUPS = 6
CAMERA_TOPICS = [f'/pano/cam{i}/image_raw' for i in range(4)]


@pytest.fixture(scope='session')
def half_rig():
    """The built-in rig at half resolution (640x544 cameras): most core, sim and evaluation tests."""
    return load_camchain(CALIB).scaled(0.5)


@pytest.fixture(scope='session')
def half_bank(half_rig):
    return ProjectionBank(half_rig, HALF_GRID)


@pytest.fixture(scope='session')
def quarter_rig():
    """The built-in rig at quarter resolution (320x272 cameras), as `replay_bags.scaled_camchain` writes it."""
    return load_camchain(CALIB).scaled(rb.SCALE)


@pytest.fixture(scope='session')
def quarter_bank(quarter_rig):
    return ProjectionBank(quarter_rig, QUARTER_GRID)


@pytest.fixture(scope='session')
def small(tmp_path_factory):
    """The node tests' rig: the quarter-resolution camchain on disk and its first `SMALL_GROUPS` groups of
    the near scene in a synthetic cache (calib, cache, rig, images, poses, n_groups)."""
    base = tmp_path_factory.getbasetemp() / 'openpano_small'
    base.mkdir(exist_ok=True)
    calib = rb.scaled_camchain(base / 'camchain_small.yaml')
    cache = base / 'synthetic'
    rig = load_camchain(calib)
    groups = sim.load_or_render_sequence(rig, sim.SceneConfig('near'), SMALL_GROUPS, sim.FIELD_PHOTOMETRIC, None,
                                         cache)
    return {'calib': str(calib), 'cache': str(cache), 'rig': rig, 'images': [g.images for g in groups],
            'poses': [g.pose for g in groups], 'n_groups': SMALL_GROUPS}


@pytest.fixture(scope='module')
def bag_rig(tmp_path_factory):
    """For writing camera bags: three distinct synthetic groups' images of the quarter-resolution rig and its
    camchain on the default topics (`CAMERA_TOPICS`), one per test module."""
    chain = rb.scaled_camchain(tmp_path_factory.mktemp('bag_rig') / 'chain.yaml', CAMERA_TOPICS)
    return {'images': rb.synthetic_images(3), 'chain': chain}
