"""A group's images: complete, or the absent cameras named."""
import numpy as np
import pytest

from openpano_ros.core.pipeline.group import Group


def test_complete_images_are_every_cameras_and_name_the_absent_ones():
    front, back = np.zeros((2, 2, 3), np.uint8), np.ones((2, 2, 3), np.uint8)
    images = Group(5, [front, back]).complete_images()
    assert isinstance(images, tuple) and len(images) == 2 and images[0] is front and images[1] is back
    with pytest.raises(ValueError, match='group 3 lacks cameras 1, 2$'):
        Group(5, [front, None, None], index=3).complete_images()
