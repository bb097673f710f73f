"""The tear measure (evaluation.metrics.tears) on layers with a known pasted patch."""
from dataclasses import replace

import cv2
import numpy as np

from openpano_ros.core.geometry.erp import band_columns, scaled_px
from openpano_ros.evaluation.metrics import band_rows
from openpano_ros.evaluation.metrics.tears import layer_tears, tear_share


def _patched(layer, rows, cols, shift_px):
    """`layer` whose remap inside rows x cols reads the source `shift_px` further right."""
    x, y = cv2.convertMaps(layer.map1, layer.map2, cv2.CV_32FC1)
    x = x.copy()
    x[np.ix_(rows, cols)] += shift_px
    map1, map2 = cv2.convertMaps(x, y, cv2.CV_16SC2)
    return replace(layer, map1=map1, map2=map2)


def _band(bank, overlap):
    width = bank.grid.width
    return band_rows(bank.grid, 60.0), band_columns(overlap.centre_column, scaled_px(72.0, width), width)


def test_the_base_layers_do_not_tear(half_rig, half_bank):
    images = [np.full((c.height, c.width, 3), 128, np.uint8) for c in half_rig.cameras]
    assert tear_share([half_bank.base(i) for i in range(len(half_rig))], images, half_bank) == 0.0


def test_a_patch_pasted_on_a_flat_image_tears_along_its_border_only(half_rig, half_bank):
    overlap = half_bank.overlaps[0]
    camera = overlap.left
    rows, cols = _band(half_bank, overlap)
    base = half_bank.base(camera)
    valid = base.valid[np.ix_(rows, cols)]
    r = np.flatnonzero(valid.all(axis=1))[len(rows) // 3: len(rows) // 3 + 10]  # 10 rows inside the band
    block_rows, block_cols = rows[r], cols[20:32]  # 10 x 12 pixels
    torn = _patched(base, block_rows, block_cols, 5.0)
    flat = np.full((half_rig.cameras[camera].height, half_rig.cameras[camera].width, 3), 90, np.uint8)
    tears, _ = layer_tears(torn, base, flat, rows, cols)
    assert tears.sum() == 2 * 10 + 2 * 12 - 1  # the block's border pixels, each step counted at its first pixel
    # the same jump where the source image has an edge everywhere (a 10 grey-level/px ramp) is no tear
    height, width = flat.shape[:2]
    ramp = np.repeat(((np.arange(width) * 10) % 250).astype(np.uint8)[None, :, None], height, 0).repeat(3, 2)
    assert layer_tears(torn, base, ramp, rows, cols)[0].sum() == 0
    # a 10 px shift spread over a 6-column raised cosine (a radius band's transition) is a ramp, no tear
    x, y = cv2.convertMaps(base.map1, base.map2, cv2.CV_32FC1)
    ramp_cols = cols[20:]
    shift = 10.0 * (0.5 - 0.5 * np.cos(np.pi * np.clip(np.arange(len(ramp_cols)) / 6.0, 0, 1)))
    x = x.copy()
    x[np.ix_(rows, ramp_cols)] += shift[None, :].astype(np.float32)  # every row of the band: no step across rows
    map1, map2 = cv2.convertMaps(x, y, cv2.CV_16SC2)
    assert layer_tears(replace(base, map1=map1, map2=map2), base, flat, rows, cols)[0].sum() == 0
    # a sub-pixel step is no tear either
    assert layer_tears(_patched(base, block_rows, block_cols, 0.5), base, flat, rows, cols)[0].sum() == 0
