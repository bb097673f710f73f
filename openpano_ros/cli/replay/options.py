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
    """ValueError naming the option when a folder above --out, --export, --png-dir or --video is a file
    (creating it would fail with only '[Errno 17] File exists')."""
    for option, value in (('--out', args.out), ('--export', args.export), ('--png-dir', args.png_dir),
                          ('--video', getattr(args, 'video', None))):
        if not value:
            continue
        existing = next(parent for parent in Path(value).absolute().parents if parent.exists())
        if not existing.is_dir():
            raise ValueError(f'{option} {value}: {existing} is a file, not a folder')


def sequence_name(bag: Path) -> str:
    """A bag's name in the outputs: the folder's name, or a file's stem."""
    bag = Path(bag)
    return bag.stem if bag.is_file() else bag.name


def video_path(args: argparse.Namespace, bag: Path) -> Path | None:
    """The MP4 of --video: its path, or DIR/<sequence>/pano.mp4 for a bare --video with --export."""
    video = getattr(args, 'video', None)
    if video is None:
        return None
    if video:
        return Path(video)
    if not args.export:
        raise ValueError('--video needs a file name (FILE.mp4), or --export DIR to write DIR/<sequence>/pano.mp4')
    return Path(args.export) / sequence_name(bag) / 'pano.mp4'


def video_options(args: argparse.Namespace, bag: Path):
    """The VideoOptions of a replay (None without --video); checked against the ERP size later."""
    path = video_path(args, bag)
    if path is None:
        return None
    from openpano_ros.cli.replay.video import VideoOptions, parse_bitrate
    return VideoOptions(path=path, codec=args.video_codec, quality=args.video_quality,
                        bitrate=parse_bitrate(args.video_bitrate), preset=args.video_preset,
                        timing=args.video_timing, fps=args.video_fps, gpx=args.video_gpx)


def check_output_options(args: argparse.Namespace) -> None:
    """At least one output, and video options that parse (before any bag is opened)."""
    if not (args.out or args.export or args.png_dir or getattr(args, 'video', None) is not None):
        raise ValueError('no output: give --out OUTPUT_BAG, --video FILE.mp4, --export DIR or --png-dir DIR')
    if getattr(args, 'video', None) is not None:
        from openpano_ros.cli.replay.video import parse_bitrate, require_av
        require_av()
        parse_bitrate(args.video_bitrate)
        if args.video == '' and not args.export:
            raise ValueError('--video needs a file name (FILE.mp4), or --export DIR to write '
                             'DIR/<sequence>/pano.mp4')
    if getattr(args, 'retry_failed', False) and not getattr(args, 'resume', False):
        raise ValueError('--retry-failed goes with --resume')
