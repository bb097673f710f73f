"""Partial warps: the seam formation renders the same ERP as with full warps, from fewer pixels."""
import numpy as np

from openpano_ros.core.methods import make_formation
from openpano_ros.core.partial_warp import PartialWarp, column_span, needed_masks
from openpano_ros.core.projection_bank import Overlap
from openpano_ros.core.scheduler import Group
from openpano_ros.core.synthetic import SceneConfig, load_or_render_sequence


def test_column_span_wraps():
    assert np.flatnonzero(column_span(8, 11, 10)).tolist() == [0, 1, 8, 9]
    assert column_span(-5, 30, 10).all()


def test_needed_pixels_follow_the_ring_and_the_fallback():
    overlaps = [Overlap(0, 0, 1, 25.0), Overlap(1, 1, 0, 75.0)]  # two cameras, seams near 25 and 75
    valid = [np.ones((4, 100), bool), np.ones((4, 100), bool)]
    valid[1][2, 40] = False  # camera 1 may own column 40 (its span 25..75) but is blind there
    needed = needed_masks(overlaps, valid, reach=5)
    assert np.flatnonzero(needed[1][0]).tolist() == list(range(20, 81))  # right of overlap 0 .. left of 1
    assert np.flatnonzero(needed[0][0]).tolist() == list(range(0, 31)) + list(range(70, 100))
    assert needed[0][2, 40] and not needed[0][1, 40]  # the fallback reads camera 0 there
    no_ring = needed_masks(overlaps[:1], valid, reach=5)
    assert all(mask.all() for mask in no_ring)


def test_partial_warps_render_the_full_warp_result(rig, bank):
    groups = load_or_render_sequence(rig, SceneConfig(kind='near'), 3)
    partial, full = make_formation('ours', bank), make_formation('ours', bank)
    for formation in (partial, full):
        for k, g in enumerate(groups):
            formation.accept(formation.radius_job(Group(g.stamp_ns, g.images, index=k))(), k)
    full._warps = [PartialWarp(layer, np.ones(layer.valid.shape, bool)) for layer in full.layers]
    assert partial.radii == full.radii and set(partial.radii.values()) != {30.0}
    # a quarter of the columns plus two seam bands and the fusion margin (unscaled: 78 % at 640 px)
    assert all(0.7 < warp.fraction < 0.85 for warp in partial._warps)
    for g in groups:
        assert np.array_equal(partial.render(g.images), full.render(g.images))
