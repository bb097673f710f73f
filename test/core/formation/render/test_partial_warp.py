"""Partial warps: the seam formation renders the same ERP as with full warps, from fewer pixels."""
import numpy as np

from openpano_ros.core.formation.methods import make_formation
from openpano_ros.core.formation.render.partial_warp import PartialWarp, column_span, margin_needed, needed_masks
from openpano_ros.core.geometry.projection_bank import Overlap
from openpano_ros.core.pipeline.group import Group
from openpano_ros.sim import SceneConfig, load_or_render_sequence


def test_column_span_wraps():
    assert np.flatnonzero(column_span(8, 11, 10)).tolist() == [0, 1, 8, 9]
    assert column_span(-5, 30, 10).all()


def test_needed_pixels_follow_the_ring_and_the_fallback():
    overlaps = [Overlap(0, 0, 1, 25.0), Overlap(1, 1, 0, 75.0)]  # two cameras, seams near 25 and 75
    valid = [np.ones((4, 100), bool), np.ones((4, 100), bool)]
    valid[1][2, 40] = False  # camera 1 may own column 40 (its span 25..75) but is blind there
    cores, strips = needed_masks(overlaps, valid, band=3, margin=2)
    assert np.flatnonzero(cores[1][0]).tolist() == list(range(22, 79))  # right of overlap 0 .. left of 1
    assert np.flatnonzero(cores[0][0]).tolist() == list(range(0, 29)) + list(range(72, 100))
    assert cores[0][2, 40] and not cores[0][1, 40]  # the fallback reads camera 0 there
    columns = {key: np.flatnonzero(mask[0]).tolist() for key, mask in strips.items()}
    assert columns == {(0, 1): [20, 21], (1, 1): [79, 80], (1, 0): [70, 71], (0, 0): [29, 30]}
    no_ring, no_strips = needed_masks(overlaps[:1], valid, band=3, margin=2)
    assert all(mask.all() for mask in no_ring) and not no_strips


def test_margin_is_needed_only_when_the_seam_nears_the_band_edge():
    overlap = Overlap(0, 0, 1, 1279.6)  # centre rounds to column 0: offsets wrap
    seam = np.array([1270, 1275, 5, 10])  # offsets -10 .. +10
    assert not margin_needed(overlap, 1, seam, 1280, band=20, margin=10)  # -10 - 10 = -20: inside
    assert not margin_needed(overlap, 0, seam, 1280, band=20, margin=10)
    assert margin_needed(overlap, 1, seam - 1, 1280, band=20, margin=10)  # -11 - 10 < -20
    assert margin_needed(overlap, 0, seam + 1, 1280, band=20, margin=10)
    assert not margin_needed(overlap, 1, seam + 1, 1280, band=20, margin=10)


def test_partial_warps_render_the_full_warp_result(half_rig, half_bank):
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 3)
    partial, full = make_formation('ours', half_bank), make_formation('ours', half_bank)
    for formation in (partial, full):
        for k, g in enumerate(groups):
            formation.accept(formation.radius_job(Group(g.stamp_ns, g.images, index=k))(), k)
    full._warps = [PartialWarp(layer, np.ones(layer.valid.shape, bool)) for layer in full.layers]
    assert partial.radii == full.radii and set(partial.radii.values()) != {30.0}
    # a quarter of the columns plus two seam bands (the fusion margins are strips), at any ERP width
    assert all(0.38 < warp.fraction < 0.5 for warp in partial._warps)
    for g in groups:
        assert np.array_equal(partial.render(g.images), full.render(g.images))
    # seams held near the band edges (the temporal constraint keeps them within the frame step of the
    # previous path) make the fusion read the margin strips
    width = half_bank.grid.width
    for formation in (partial, full):
        for p, tracker in formation.trackers.items():
            edge = partial._band - 10 if p % 2 else 10 - partial._band
            tracker._previous = np.full(half_bank.grid.height, round(tracker.centre_column) + edge) % width
    assert np.array_equal(partial.render(groups[0].images), full.render(groups[0].images))
    overlaps = half_bank.overlaps
    assert all(margin_needed(overlaps[p], overlaps[p].left if p % 2 else overlaps[p].right,
                             path.columns, width, partial._band, partial.fusion.read_margin)
               for p, path in partial.last_render.seams.items())
