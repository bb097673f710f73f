"""The source tree's files the tests read: the repository root, the built-in camchain, config/."""
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CALIB = REPO / 'calib' / 'openpano_rig.yaml'
CONFIG = REPO / 'config'
README = REPO / 'README.md'
