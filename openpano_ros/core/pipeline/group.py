"""The one record of a synchronized camera group, from every source (cameras, bags, the
synchronizer's output, synthetic scenes) to the scheduler."""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TypeGuard

import numpy as np

from openpano_ros.core.navigation.rig_poses import Pose


@dataclass
class Group:
    """One image per camera (None = the camera is absent) and the group's source stamp.

    `stamp_ns` is None only for a live source that stamps when it publishes; `stamps_ns` holds the
    cameras' own stamps where they differ (approximate synchronization); `index` is the
    processed-group index the scheduler sets (or a source's running index before that); `pose` is
    the rig's pose at the group's stamp where the navigation data gives one."""

    stamp_ns: int | None
    images: Sequence[np.ndarray | None]
    arrival: float = field(default_factory=time.monotonic)  # when all views were available
    index: int = -1
    stamps_ns: Sequence[int] = ()
    pose: Pose | None = None

    def complete_images(self) -> tuple[np.ndarray, ...]:
        """The images of a group every camera is in (what a method's state jobs read)."""
        if not all_present(self.images):
            absent = ', '.join(str(i) for i, image in enumerate(self.images) if image is None)
            raise ValueError(f'group {self.index} lacks cameras {absent}')
        return tuple(self.images)


def all_present(images: Sequence[np.ndarray | None]) -> TypeGuard[Sequence[np.ndarray]]:
    """Whether no camera is absent."""
    return all(image is not None for image in images)
