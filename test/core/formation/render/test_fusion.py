"""Two-band fusion: weight normalisation, identity, low-band transition, reduced-resolution low band,
wrap continuity."""
import cv2
import numpy as np
import pytest

from openpano_ros.core.formation.render.fusion import FusionParams, TwoBandFusion, fusion_masks, fusion_weights
from openpano_ros.core.formation.render.low_band import low_band
from openpano_ros.core.formation.render.ownership import ownership_masks, wrapped_feather
from openpano_ros.core.formation.render.seams import SeamPath
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import Overlap

H, W, N = 160, 640, 4


def ring(width=W, n=N):
    """Cameras centred at width/n * (i + 1/2); overlaps at the bisectors width/n * (i + 1)."""
    spacing = width // n
    return [Overlap(k, k, (k + 1) % n, float((spacing * (k + 1)) % width)) for k in range(n)]


def ring_masks(height=H, width=W, n=N, half_span=None):
    spacing = width // n
    half_span = half_span or int(0.8 * spacing)
    x = np.arange(width)
    masks = []
    for i in range(n):
        distance = np.abs(np.mod(x - spacing * (i + 0.5) + width / 2, width) - width / 2)
        masks.append(np.broadcast_to(distance < half_span, (height, width)).copy())
    return masks


def ring_confidence(masks, n=N, width=W):
    """Confidence falling off linearly from each camera's centre column (like Layer.weight)."""
    spacing = width // n
    x = np.arange(width)
    out = []
    for i, m in enumerate(masks):
        distance = np.abs(np.mod(x - spacing * (i + 0.5) + width / 2, width) - width / 2)
        out.append(np.where(m, np.clip(1 - distance / width, 0, 1)[None, :], 0).astype(np.float32))
    return out


def wavy_seams(overlaps, height=H, width=W, amplitude=15, seed=0):
    rng = np.random.default_rng(seed)
    y = np.arange(height)
    seams = {}
    for o in overlaps:
        phase = rng.uniform(0, 2 * np.pi)
        columns = np.round(o.centre_column + amplitude * np.sin(y / 25.0 + phase)).astype(np.int32)
        seams[o.index] = SeamPath(np.mod(columns, width), 72, 0.0)
    return seams


def textured(height, width, seed):
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (0, 0), 2.0)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)


def check_weights(weights, masks):
    total = np.sum(weights, axis=0)
    covered = np.any(masks, axis=0)
    assert np.abs(total[covered] - 1).max() <= 1e-6
    assert np.all(total[~covered] == 0)
    for w, m in zip(weights, masks):
        assert np.all(w[~m] == 0) and w.min() >= 0


def test_weights_sum_to_one_and_vanish_outside_masks():
    overlaps = ring()
    rng = np.random.default_rng(1)
    masks = ring_masks()
    masks[1][40:90, :] = False  # owner invalid where others are valid
    masks[2][:, 200:260] &= rng.random((H, 60)) > 0.3  # ragged mask edge inside a seam zone
    masks[3][150:, :] = False
    for m in masks:
        m[:3] = False  # uncovered rows
    confidence = [np.where(m, rng.uniform(0.1, 1, m.shape), 0).astype(np.float32) for m in masks]
    seams = wavy_seams(overlaps)
    for seam_arg in (seams, None, {0: seams[0]}):  # seams, confidence fallback, one seam only
        wide, narrow = fusion_weights(masks, confidence, overlaps, seam_arg)
        check_weights(wide, masks)
        check_weights(narrow, masks)
    wide, narrow = fusion_weights(masks, None, overlaps, seams)  # no confidence maps: equal weights
    check_weights(wide, masks)
    check_weights(narrow, masks)


def test_feathers_have_the_paper_widths_and_follow_the_seams():
    overlaps = ring()
    masks = [np.ones((H, W), bool) for _ in range(N)]
    seams = wavy_seams(overlaps)
    wide, narrow = fusion_weights(masks, None, overlaps, seams)
    owners = ownership_masks(overlaps, seams, N, H, W)
    assert np.array_equal(np.sum(owners, axis=0), np.ones((H, W)))  # a partition
    for o in overlaps:
        s = seams[o.index].columns
        for y in (0, 77, 159):
            ramp_w = wide[o.right][y, np.mod(s[y] + np.arange(-12, 12), W)]
            ramp_n = narrow[o.right][y, np.mod(s[y] + np.arange(-12, 12), W)]
            assert np.count_nonzero((ramp_w > 0) & (ramp_w < 1)) == 16
            assert np.count_nonzero((ramp_n > 0) & (ramp_n < 1)) == 3 - 1  # ramp values 1/3, 2/3
            assert ramp_w[12] == pytest.approx(0.5 + 0.5 / 16)  # first column of the right camera
            assert ramp_n[12] == pytest.approx(0.5 + 0.5 / 3)
            assert owners[o.right][y, s[y]] and owners[o.left][y, (s[y] - 1) % W]
    # box feather of the confidence fallback has the same ramp
    step = np.zeros((4, 64), bool)
    step[:, 32:] = True
    ramp = wrapped_feather(step, 16.0)[0]
    assert ramp[32] == pytest.approx(0.5 + 0.5 / 16) and ramp[23] == 0 and ramp[24] > 0 and ramp[40] == 1


def test_identical_layers_are_reproduced():
    overlaps = ring()
    masks = ring_masks()
    image = textured(H, W, 2)
    layers = [image] * N
    fusion = TwoBandFusion(ErpGrid(W, H), N)
    for seams in (wavy_seams(overlaps), None):  # seams, or ownership by confidence
        out = fusion(layers, masks, seams, overlaps, ring_confidence(masks))
        assert np.abs(out.astype(int) - image).max() <= 1


def test_pixels_no_camera_sees_are_black_and_the_rest_is_reproduced():
    """An ERP that the rig covers only partly (a narrow vertical field of view): the rows no camera
    sees are black, wherever the seams run; every seen pixel is the common image."""
    overlaps = ring()
    masks = ring_masks()
    for m in masks:
        m[:30], m[-25:] = False, False
    image = textured(H, W, 5)
    fusion = TwoBandFusion(ErpGrid(W, H), N)
    for seams in (wavy_seams(overlaps), None):
        out = fusion([image] * N, masks, seams, overlaps, ring_confidence(masks))
        assert not out[:30].any() and not out[-25:].any()
        assert np.abs(out[30:-25].astype(int) - image[30:-25]).max() <= 1


def test_colour_step_gets_a_16_px_transition():
    height = 64
    overlaps = ring()  # seam of overlap 0 (cameras 0 | 1) at column 160
    masks = [np.ones((height, W), bool)] * N
    dark = np.full((height, W, 3), 60, np.uint8)
    bright = np.full((height, W, 3), 200, np.uint8)
    seams = {o.index: SeamPath(np.full(height, int(o.centre_column), np.int32), 72, 0.0) for o in overlaps}
    fusion = TwoBandFusion(ErpGrid(W, height), N)
    out = fusion([dark, bright, bright, dark], masks, seams, overlaps).astype(float)
    profile = out[height // 2, 120:200, 0]
    assert np.all(np.diff(profile) >= 0)  # monotonic
    inside = np.flatnonzero((profile > 60) & (profile < 200))
    assert len(inside) == 16  # the wide (16 px) low-band feather, not the narrow 3 px one
    assert profile[inside[0] - 1] == 60 and profile[inside[-1] + 1] == 200
    expected = 60 + 140 * np.clip(0.5 + (np.arange(120, 200) - 160 + 0.5) / 16, 0, 1)
    assert np.abs(profile - expected).max() <= 1.0
    # high-frequency detail on top of the step keeps the narrow feather: texture is not cross-faded
    texture = textured(height, W, 4).astype(int) - 128
    a = np.clip(dark + texture // 4, 0, 255).astype(np.uint8)
    b = np.clip(bright + np.roll(texture, 7, 1) // 4, 0, 255).astype(np.uint8)
    out = fusion([a, b, b, a], masks, seams, overlaps).astype(int)
    assert np.array_equal(out[:, 170:230], b[:, 170:230])  # beyond the wide feather: camera 1 only
    assert np.abs(out[:, 162:168] - b[:, 162:168]).mean() < np.abs(out[:, 162:168] - a[:, 162:168]).mean()


def test_reduced_resolution_low_band_matches_full_resolution():
    height, width = 320, 640
    image = textured(height, width, 5)
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    mask = np.ones((height, width), bool)
    mask[:, 500:] = False
    mask[250:, :] = False
    mask[100:140, 100:180] = False
    full = low_band(image, mask, FusionParams(low_band_scale=1))
    reduced = low_band(image, mask, FusionParams(low_band_scale=4))
    diff = np.abs(full - reduced)[mask]
    psnr = 10 * np.log10(255 ** 2 / np.mean(diff ** 2))
    assert diff.mean() < 0.5 and psnr > 40, (diff.mean(), psnr)
    # the low band is a genuine low pass of the masked image (not the image itself)
    assert np.abs(full - image)[mask].mean() > 5


def test_wrap_continuity_and_roll_equivariance():
    overlaps = ring()  # overlap 3 has its seam around column 0
    masks = ring_masks()
    x = np.arange(W)
    periodic = (128 + 60 * np.sin(2 * np.pi * x / W))[None, :, None] * np.ones((H, 1, 3))
    gains = [1.0, 1.15, 0.9, 1.25]
    layers = [np.clip(periodic / g, 0, 255).astype(np.uint8) for g in gains]
    seams = wavy_seams(overlaps, amplitude=10, seed=3)
    fusion = TwoBandFusion(ErpGrid(W, H), N)
    out = fusion(layers, masks, seams, overlaps, gains=gains).astype(int)
    truth = np.clip(periodic, 0, 255)
    assert np.abs(out - truth).max() <= 2  # exposure-compensated layers fuse to the truth
    jump = np.abs(out[:, 0] - out[:, -1]).max()
    assert jump <= 2
    # uncompensated: visible exposure step, spread smoothly (no jump at the wrap larger than elsewhere)
    raw = fusion(layers, masks, seams, overlaps).astype(int)
    steps = np.abs(np.diff(np.concatenate([raw, raw[:, :1]], axis=1), axis=1))
    assert steps[:, -1].max() <= steps.max()
    assert steps.max() <= 6
    # rolling the whole scene by W/2 rolls the result
    shift = W // 2
    rolled_overlaps = [Overlap(o.index, o.left, o.right, (o.centre_column + shift) % W) for o in overlaps]
    rolled_seams = {k: SeamPath(np.mod(p.columns + shift, W).astype(np.int32), 72, 0.0) for k, p in seams.items()}
    rolled = fusion([np.roll(a, shift, 1) for a in layers], [np.roll(m, shift, 1) for m in masks], rolled_seams,
                    rolled_overlaps, gains=gains).astype(int)
    assert np.abs(rolled - np.roll(out, shift, 1)).max() <= 1


def test_gains_scale_the_output():
    overlaps = ring()
    masks = ring_masks()
    image = textured(H, W, 6)
    fusion = TwoBandFusion(ErpGrid(W, H), N)
    out = fusion([image] * N, masks, wavy_seams(overlaps), overlaps, gains=[(0.5, 0.5, 0.5)] * N).astype(int)
    assert np.abs(out - np.floor(image * 0.5 + 0.5)).max() <= 1


@pytest.mark.parametrize('with_seams', [True, False])
def test_threads_do_not_change_the_result(with_seams):
    overlaps = ring()
    masks = ring_masks()
    layers = [textured(H, W, 10 + i) for i in range(N)]
    seams = wavy_seams(overlaps) if with_seams else None
    gains = [(1.1, 0.9, 1.0), (0.8, 1.0, 1.2), (1.0, 1.0, 1.0), (1.3, 1.1, 0.7)]
    single, threaded = (TwoBandFusion(ErpGrid(W, H), N, threads=t) for t in (1, 3))
    expected = single(layers, masks, seams, overlaps, ring_confidence(masks), gains)
    assert np.array_equal(threaded(layers, masks, seams, overlaps, ring_confidence(masks), gains), expected)
    for a, b in zip(single.weights(masks, seams, overlaps), threaded.weights(masks, seams, overlaps)):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_params_scale_with_the_erp_width():
    params = FusionParams()
    assert params.scaled_to(1280) == params
    half = params.scaled_to(640)
    assert (half.sigma, half.wide_feather, half.narrow_feather, half.low_band_scale) == (4.0, 8.0, 1.5, 2)


def test_fusion_masks_hold_every_invalid_run_and_the_fallback_fills_them():
    """The invalid runs of FusionMasks rebuild each mask exactly; a camera's holes inside its span
    take the fallback camera (identical layers: the image itself), pixels no camera sees are black."""
    overlaps = ring()
    rng = np.random.default_rng(5)
    masks = ring_masks()
    for mask in masks:
        for _ in range(40):
            y, x = rng.integers(0, H - 8), rng.integers(0, W - 30)
            mask[y:y + rng.integers(1, 8), x:x + rng.integers(1, 30)] = False
    masks[0][:, 0] = False
    masks[N - 1][:, 0] = False  # column 0: seen by no camera
    prepared = fusion_masks(masks)
    for i, mask in enumerate(masks):
        rebuilt = np.ones_like(mask)
        for y in range(H):
            for k in range(prepared.gap_rows[i][y], prepared.gap_rows[i][y + 1]):
                rebuilt[y, prepared.gap_starts[i][k]:prepared.gap_stops[i][k]] = False
        assert np.array_equal(rebuilt, mask)
    seams = wavy_seams(overlaps)
    layers = [textured(H, W, 20 + i) for i in range(N)]
    for layer, mask in zip(layers, masks):
        layer[~mask] = (255, 0, 255)  # a camera's pixels where it is invalid must never be read
    fusion = TwoBandFusion(ErpGrid(W, H), N)
    confidence = ring_confidence(masks)
    out = fusion(layers, prepared, seams, overlaps, confidence)
    assert np.array_equal(out, fusion(layers, masks, seams, overlaps, confidence))
    owners = ownership_masks(overlaps, seams, N, H, W)
    x = np.arange(W)
    far = np.ones((H, W), bool)  # beyond the feathers and low-band reach of every seam
    for path in seams.values():
        far &= np.abs(np.mod(x[None, :] - path.columns[:, None] + W // 2, W) - W // 2) > 12
    seen = np.logical_or.reduce(masks)
    holes = far & seen & np.logical_or.reduce([o & ~m for o, m in zip(owners, masks)])
    assert holes.sum() > 500
    _, narrow = fusion.weights(masks, seams, overlaps, confidence)
    expected = np.floor(sum(w[:, :, None].astype(np.float64) * layer for w, layer in zip(narrow, layers)) + 0.5)
    assert np.abs(out[holes] - expected[holes]).max() <= 1
    assert np.all(out[~seen] == 0) and (~seen).sum() >= H


def test_one_channel_fusion_is_each_channel_of_the_rgb_fusion():
    """The per-channel arithmetic does not depend on the channel count (the RGB path is unrolled)."""
    overlaps = ring()
    masks = ring_masks()
    seams = wavy_seams(overlaps)
    grey = [textured(H, W, 30 + i)[:, :, :1].copy() for i in range(N)]
    gains = [1.2, 0.85, 1.0, 1.6]
    rgb = TwoBandFusion(ErpGrid(W, H), N)([np.repeat(g, 3, axis=2) for g in grey], masks, seams, overlaps,
                                          ring_confidence(masks), [(g, g, g) for g in gains])
    mono = TwoBandFusion(ErpGrid(W, H), N, channels=1)(grey, masks, seams, overlaps, ring_confidence(masks), gains)
    assert rgb.std() > 10
    for c in range(3):
        assert np.array_equal(mono[:, :, 0], rgb[:, :, c])


def test_low_bands_of_the_needed_columns_only_give_the_same_erp(monkeypatch):
    """Block means and blur evaluated on the runs of needed columns only (what a render does) give
    the ERP of low bands evaluated everywhere, bit for bit."""
    import openpano_ros.core.formation.render.fusion as fusion_module
    overlaps = ring()
    masks = ring_masks()
    seams = wavy_seams(overlaps, amplitude=25, seed=3)
    layers = [textured(H, W, 40 + i) for i in range(N)]
    gains = [(1.1, 0.9, 1.0), (0.8, 1.0, 1.2), (1.0, 1.0, 1.0), (1.3, 1.1, 0.7)]
    needed = fusion_module._needed_low_columns
    partial = TwoBandFusion(ErpGrid(W, H), N)
    parts = needed(fusion_module.ownership_spans(overlaps, seams, N, H, W), N, W, partial._low[0].scale,
                   partial._low[0].w, partial._radius + 1, partial._low[0].pad)
    assert all(0 < p.sum() < p.size for p in parts)  # the runs are a part of the columns
    expected = partial(layers, masks, seams, overlaps, ring_confidence(masks), gains).copy()
    monkeypatch.setattr(fusion_module, '_needed_low_columns', lambda spans, n, *rest: needed(None, n, *rest))
    full = TwoBandFusion(ErpGrid(W, H), N)(layers, masks, seams, overlaps, ring_confidence(masks), gains)
    assert np.array_equal(full, expected)
