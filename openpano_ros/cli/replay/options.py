"""Replay settings: the stitcher's settings table, a --config params file and the command line."""
from __future__ import annotations

import argparse

from openpano_ros.core.pipeline.settings import read_params_file, resolve
from openpano_ros.paths import default_calib


def resolve_settings(args: argparse.Namespace) -> dict:
    """The stitcher settings of a replay: the table's defaults <- the --config params file <- the
    command-line options, all checked by core.pipeline.settings (as the node checks them)."""
    params = read_params_file(args.config) if args.config else {}
    options = {'calib': args.calib, 'method': args.method, 'image_topics': args.topics,
               'sync_tolerance_s': args.sync_tolerance, 'sync_buffer': args.sync_buffer, 'sectors': args.sectors}
    if args.erp_size:
        options['erp_width'], options['erp_height'] = args.erp_size
    if args.compressed:
        options['publish_compressed'] = True
    settings = resolve({**params, **{k: v for k, v in options.items() if v is not None}}, 'replay')
    settings['calib'] = settings['calib'] or default_calib()
    return settings
