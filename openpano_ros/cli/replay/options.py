"""Replay settings: the stitcher's settings table, a --config params file and the command line."""
from __future__ import annotations

import argparse
from pathlib import Path

from openpano_ros.core.pipeline.assembly import load_rig
from openpano_ros.core.pipeline.memory_model import check_memory
from openpano_ros.core.pipeline.settings import read_params_file, resolve
from openpano_ros.paths import default_calib


def resolve_settings(args: argparse.Namespace) -> dict:
    """The stitcher settings of a replay: the table's defaults <- the --config params file <- the
    command-line options, all checked by core.pipeline.settings (as the node checks them), and
    refused when the memory model needs more than `memory_limit_mb` (as the node refuses them)."""
    params = read_params_file(args.config) if args.config else {}
    options = {'calib': args.calib, 'method': args.method, 'image_topics': args.topics,
               'sync_tolerance_s': args.sync_tolerance, 'sync_buffer': args.sync_buffer, 'sectors': args.sectors}
    if args.erp_size:
        options['erp_width'], options['erp_height'] = args.erp_size
    if args.compressed:
        options['publish_compressed'] = True
    settings = resolve({**params, **{k: v for k, v in options.items() if v is not None}}, 'replay')
    settings['calib'] = settings['calib'] or default_calib()
    check_memory(settings, load_rig(settings)[1])  # over the limit: refused before anything is allocated
    return settings


def check_output_paths(args: argparse.Namespace) -> None:
    """ValueError naming the option when a folder above --out, --export or --png-dir is a file
    (creating it would fail with only '[Errno 17] File exists')."""
    for option, value in (('--out', args.out), ('--export', args.export), ('--png-dir', args.png_dir)):
        if not value:
            continue
        existing = next(parent for parent in Path(value).absolute().parents if parent.exists())
        if not existing.is_dir():
            raise ValueError(f'{option} {value}: {existing} is a file, not a folder')
