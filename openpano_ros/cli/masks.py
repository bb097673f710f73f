"""`openpano calib-check CAMCHAIN --masks-from BAG`: masks of the rig's own body from a recording in
which the rig moves (core.geometry.body_masks), written as camK_mask.png beside the camchain (0 = body),
with the camchain lines that use them and the share of each camera's field of view they mask.

Pairs of consecutive groups are taken at `--mask-pairs` places spread evenly over the bag, on the
cameras' image topics (the camchain's `rostopic`s). Nothing is written unless every camera's mask
was found; an existing mask file is kept unless `--force`.
"""
from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from openpano_ros.core.geometry.body_masks import MIN_PAIRS, StillRecording, field_of_view, find_body
from openpano_ros.core.geometry.rig import Rig, load_camchain
from openpano_ros.ros import bag_groups, bag_io
from openpano_ros.ros.topics import camera_topics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--masks-from', metavar='BAG', help="write masks of the rig's body found in this rosbag2 "
                        'recording (the rig moving) as camK_mask.png beside the camchain')
    parser.add_argument('--mask-pairs', type=int, default=12,
                        help='pairs of consecutive groups read for --masks-from (default: %(default)s)')
    parser.add_argument('--sync-tolerance-s', type=float, default=0.0,
                        help='stamp tolerance of a group for --masks-from (s; default: exact stamps)')
    parser.add_argument('--force', action='store_true', help='overwrite existing mask files')


def read_groups(bag: str | Path, rig: Rig, choose: Callable[[int], set[int]], tolerance_s: float = 0.0
                ) -> tuple[dict[int, Sequence[np.ndarray | None]], list[str]]:
    """The images of the complete groups of the bag whose indices `choose` picks from its estimated
    group count, on the cameras' image topics; and the unusable messages' errors."""
    topics = camera_topics(rig)
    reader = bag_io.opened_bag(bag)
    errors: list[str] = []
    kept: dict[int, Sequence[np.ndarray | None]] = {}
    try:
        connections = bag_io.resolve_camera_connections(reader, topics, bag)
        wanted = choose(bag_groups.estimate_groups(reader, connections))
        groups = bag_groups.iter_image_groups(reader, topics, connections, tolerance_ns=round(tolerance_s * 1e9),
                                          on_error=lambda e: errors.append(str(e)),
                                          check=lambda k, shape, topic: rig.cameras[k].check_image_shape(shape, topic))
        for n, group in enumerate(groups):
            if n in wanted:
                kept[n] = group.images
            if n >= max(wanted, default=0):
                break
    finally:
        reader.close()
    return kept, errors


def read_pairs(bag: str | Path, rig: Rig, count: int, tolerance_s: float = 0.0) -> list[list[tuple]]:
    """Per camera, the images of `count` pairs of consecutive groups spread evenly over the bag."""
    starts: set[int] = set()

    def choose(total: int) -> set[int]:
        starts.update(int(s) for s in np.linspace(0, max(total - 2, 0), count).round())
        return starts | {s + 1 for s in starts}

    kept, errors = read_groups(bag, rig, choose, tolerance_s)
    pairs = [(kept[s], kept[s + 1]) for s in sorted(starts) if s in kept and s + 1 in kept]
    if len(pairs) < MIN_PAIRS:
        raise ValueError(f'bag {bag}: {len(pairs)} pairs of consecutive complete groups on '
                         f'{", ".join(camera_topics(rig))} (need {MIN_PAIRS})'
                         + (f'; {len(errors)} unusable messages, first: {errors[0]}' if errors else ''))
    return [[(a[i], b[i]) for a, b in pairs] for i in range(len(rig))]


def run(args: argparse.Namespace) -> int:
    rig = load_camchain(args.camchain, body_frame=args.body_frame, log_warnings=False)
    paths = [Path(args.camchain).parent / f'{cam.name}_mask.png' for cam in rig.cameras]
    existing = [p for p in paths if p.exists()]
    if existing and not args.force:
        raise ValueError(f'{existing[0]} exists; pass --force to overwrite it')
    if args.mask_pairs < MIN_PAIRS:
        raise ValueError(f'--mask-pairs must be at least {MIN_PAIRS}, got {args.mask_pairs}')
    pairs = read_pairs(args.masks_from, rig, args.mask_pairs, args.sync_tolerance_s)
    masks, shares = [], []
    for cam, camera_pairs in zip(rig.cameras, pairs):
        flip = (lambda a: a[::-1, ::-1]) if cam.upside_down else (lambda a: a)  # delivered <-> calibrated
        try:
            found = find_body(camera_pairs, flip(field_of_view(cam)))
        except StillRecording as exc:
            raise ValueError(f'bag {args.masks_from}: {cam.name}: {exc}') from None
        masks.append(np.where(flip(found.body), 0, 255).astype(np.uint8))
        shares.append(found.share)
    for path, mask in zip(paths, masks):
        if not cv2.imwrite(str(path), mask):
            raise ValueError(f'cannot write {path}')
    print(f"masks of the rig's body from {len(pairs[0])} pairs of groups of {args.masks_from}:")
    for cam, path, share in zip(rig.cameras, paths, shares):
        print(f'  {cam.name}: {100 * share:.1f} % of the field of view masked, {path}')
    print(f'camchain lines ({args.camchain}: add the mask line under each camera):')
    for cam, path in zip(rig.cameras, paths):
        print(f'{cam.name}:\n  mask: {path.name}')
    return 0
