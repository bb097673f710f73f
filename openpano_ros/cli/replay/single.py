"""One bag through the stitcher of the settings (core.pipeline.assembly), with clean stops on signals."""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from openpano_ros.cli.associate import load_navigation, plausibility_of, write_nav_csv
from openpano_ros.cli.export import DatasetExporter, dump_json
from openpano_ros.cli.power import DEFAULT_SYSFS, PowerSampler, find_channel
from openpano_ros.cli.replay.feed import GroupFeed, ReplayRun
from openpano_ros.cli.replay.options import check_output_options, resolve_settings, sequence_name, video_options
from openpano_ros.cli.replay.report import ErrorReport, Progress, print_summary, replay_stats
from openpano_ros.cli.replay.sink import OutputSink
from openpano_ros.core.navigation.pose_association import associate_groups
from openpano_ros.core.navigation.rig_poses import mounting_from_setting, rig_pose_of
from openpano_ros.core.pipeline.assembly import assemble, load_rig
from openpano_ros.core.pipeline.process_tuning import tune_process
from openpano_ros.core.pipeline.settings import OFFLINE_SCHEDULE
from openpano_ros.ros import bag_groups, bag_io
from openpano_ros.ros.bag_io import ReadCounters
from openpano_ros.ros.topics import camera_topics


class StopSignals:
    """Stop request from SIGINT / SIGTERM / SIGHUP. The first one sets `event`; later ones are
    counted and answered with one line, never raised, so nothing interrupts the closing of the outputs."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self.repeated = 0
        self._previous: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}

    def _handler(self, signum, frame) -> None:
        if self.event.is_set():
            self.repeated += 1
            try:  # os.write: no re-entry into a print the main thread was in the middle of
                os.write(sys.stderr.fileno(), b'openpano: stopping: closing the outputs first (SIGKILL aborts)\n')
            except (OSError, ValueError):
                pass
            return
        self.signal = signum
        self.event.set()

    def install(self) -> None:
        for sig in self.SIGNALS:
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def navigation(args: argparse.Namespace):
    """(records, clock) of --mavlink, or None."""
    if not args.mavlink:
        return None
    return load_navigation(args.mavlink, args.input, time_source=args.time_source, clock=args.clock,
                           clock_a=args.clock_a, clock_b=args.clock_b, imu_topic=args.imu_topic,
                           plausibility=plausibility_of(args))


def group_poses(nav_source, settings: dict, args: argparse.Namespace, bag: Path) -> tuple:
    """(pose at a group stamp or None, poses rejected): the rig's pose through `rig_mounting`, as
    the node gets it from `pose_topic`: from --mavlink where given, else from the bag's own
    PoseStamped messages on `pose_topic` (a bag recorded beside nav_bridge), else none."""
    mounting = mounting_from_setting(settings['rig_mounting'], 'rig_mounting')
    if nav_source is not None:
        records, clock = nav_source
        return (lambda stamp_ns: rig_pose_of(associate_groups([stamp_ns], records, clock, args.max_gap,
                                                              args.gnss_max_gap)[0], mounting)), 0
    track, rejected = bag_io.read_pose_track(bag, settings['pose_topic'], mounting)
    return track.at, rejected


def power_channel(args: argparse.Namespace):
    """The INA3221 channel to sample: --power-sysfs (must exist), else the Jetson's if present."""
    if args.power_sysfs:
        channel = find_channel(args.power_sysfs, args.power_label)
        if channel is None:
            raise ValueError(f'--power-sysfs {args.power_sysfs}: no INA3221 channel labelled '
                             f'{args.power_label!r} (in*_label with in*_input and curr*_input)')
        return channel
    return find_channel(DEFAULT_SYSFS, args.power_label) if Path(DEFAULT_SYSFS).is_dir() else None


def check_outputs(args: argparse.Namespace, bag: Path, out: Path | None, video=None) -> None:
    check_output_options(args)
    if out is not None and out.exists():
        raise ValueError(f'output {out} exists already (rosbag2 writers do not overwrite)')
    if args.export:
        seq_dir = Path(args.export) / sequence_name(bag)
        if (seq_dir / 'manifest.json').exists():
            raise ValueError(f'{seq_dir} holds an export already (manifest.json); remove it first')
    if video is not None and video.path.exists():
        raise ValueError(f'video {video.path} exists already; remove it first')
    if args.rate is not None and not args.rate > 0:
        raise ValueError(f'--rate must be > 0, got {args.rate}')


def replay_bag(args: argparse.Namespace) -> int:
    """Replay one bag; returns the exit code (130 when interrupted). The signal handlers stay
    installed until the bag, the exports and the stats file are written."""
    stop = StopSignals()
    stop.install()
    try:
        return _replay_bag(args, stop)
    finally:
        stop.restore()


def _replay_bag(args: argparse.Namespace, stop: StopSignals) -> int:
    bag, out = Path(args.input), (Path(args.out) if args.out else None)
    name = f'openpano replay {bag.name}' if args.quiet else 'openpano replay'
    settings = resolve_settings(args)
    if args.rate is None:  # --fast: every group at full quality, whatever the machine's speed
        settings.update(OFFLINE_SCHEDULE)
    else:
        tune_process()  # the node's process settings (allocator reuse, GIL switch interval)
    _, rig = load_rig(settings)
    topics = camera_topics(rig, settings['image_topics'])  # the rule of the nodes
    video_opts = video_options(args, bag)
    check_outputs(args, bag, out, video_opts)
    channel = power_channel(args)
    nav_source = navigation(args)
    reader = bag_io.opened_bag(bag)
    try:
        connections = bag_io.resolve_camera_connections(reader, topics, bag)
        total = bag_groups.estimate_groups(reader, connections)
    finally:
        reader.close()
    if args.max_groups:
        total = min(total, args.max_groups)
    sink = exporter = pipeline = sampler = run = nav = video = None
    counters = ReadCounters()
    progress = Progress(name, 0, False, on_update=getattr(args, 'progress_hook', None))
    errors = ErrorReport(progress, name)
    start = time.monotonic()
    try:
        pipeline = assemble(settings, rig=rig)  # the node's stitcher, from the same settings
        grid = pipeline.grid
        if args.export:
            exporter = DatasetExporter(args.export, sequence_name(bag), settings['calib'],
                                       raw=args.export_raw, fmt=args.image_format, quality=args.image_quality)
        if video_opts is not None:
            video = open_video(video_opts, settings, grid, rig)
        sink = OutputSink(out, args.storage, settings, grid, png_dir=Path(args.png_dir) if args.png_dir else None,
                          image_format=args.image_format, image_quality=args.image_quality, exporter=exporter,
                          video=video)
        progress.total = total
        progress.enabled = not args.no_progress and (args.progress or sys.stderr.isatty()) and not args.quiet
        if channel is not None:
            sampler = PowerSampler(channel).start()
        start = progress.start = time.monotonic()

        def check(camera: int, shape: tuple[int, ...], topic: str) -> None:  # declared, then decoded
            rig.cameras[camera].check_image_shape(shape, topic)

        feed = GroupFeed(bag, topics, settings, check, errors, counters, stop.event, args.max_groups)
        run = ReplayRun(pipeline.scheduler, sink, feed, stop.event, progress, errors, exporter is not None,
                        *group_poses(nav_source, settings, args, bag))
        feed.thread.start()
        if args.rate is None:  # --fast
            run.fast(args.sync_jobs)
        else:
            run.paced(args.rate)
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the handler was installed
        stop.event.set()
        stop.signal = stop.signal or signal.SIGINT
    finally:
        stop.event.set()
        for thread in run.threads if run is not None else ():
            if thread.is_alive():
                thread.join(timeout=10)
        progress.finish(len(run.arrivals) if run is not None else 0)
        try:
            if sink is not None:
                sink.flush()
                if nav_source is not None and sink.stamps:
                    records, clock = nav_source
                    nav = associate_groups(sorted(sink.stamps), records, clock, args.max_gap, args.gnss_max_gap)
                    sink.write_nav(nav)
        finally:
            if sink is not None:
                sink.close()
            elif video is not None:  # the sink did not open: no partial file left
                video.abort()
            if pipeline is not None:
                pipeline.close()
            if sampler is not None:
                sampler.stop()
    elapsed = time.monotonic() - start
    if run is None or pipeline is None or sink is None:  # interrupted before the output was opened (run comes last)
        print(f'{name}: interrupted before the first group', file=sys.stderr)
        return 130
    interrupted = stop.signal is not None
    stats = replay_stats(args, settings, bag, out, run, pipeline.routing, connections, grid, counters, errors,
                          sampler, nav, elapsed, interrupted)
    if video is not None:
        stats['video'] = finish_video(video, nav, settings, args, bag)
    if args.stats:
        Path(args.stats).parent.mkdir(parents=True, exist_ok=True)
        dump_json(Path(args.stats), stats)
    if exporter is not None:
        finish_export(exporter, args, settings, bag, counters, stats, nav, interrupted)
    written = sink.written
    where = out if out is not None else video.options.path if video is not None else args.export or args.png_dir
    if not args.quiet:
        print_summary(bag, where, stats, counters)
    args._stats = stats
    if interrupted:
        print(f'{name}: interrupted: {written} ERPs written, {where} closed', file=sys.stderr)
        return 130
    if run.feed.fatal:
        raise ValueError(f'{run.feed.fatal[0]} ({written} ERPs written to {where})')
    if not written:
        raise ValueError(f'{bag}: no ERP written: {counters.groups} groups ({counters.incomplete} incomplete, '
                         f'{counters.skipped} skipped, {counters.late} late, {counters.implausible} implausible '
                         f'stamps, {sum(errors.by_topic.values())} errors); topics {", ".join(topics)}')
    return 0


def finish_export(exporter, args, settings: dict, bag: Path, counters: ReadCounters, stats: dict, nav,
                   interrupted: bool) -> None:
    nav_rows = None
    if nav is not None:
        write_nav_csv(str(exporter.nav_path), nav)
        nav_rows = len(nav)
    counts = {'groups': counters.groups, 'incomplete': counters.incomplete, 'skipped': counters.skipped,
              'errors': counters.errors, 'dropped': stats['dropped'], 'erp': stats['groups']['written']}
    params = {**settings, 'mode': stats['mode'], 'rate_hz': args.rate, 'sync_jobs': args.sync_jobs,
              'storage': args.storage}
    files = {}
    video = stats.get('video')
    if video and video['frames']:
        for key, name in (('video', 'path'), ('video_frames', 'frames_csv'), ('video_gpx', 'gpx')):
            path = Path(video[name]) if video.get(name) else None
            if path is not None and path.exists() and path.resolve().parent == exporter.dir.resolve():
                files[key] = path.name
    exporter.finish(bag=bag, method=settings['method'], parameters=params, counts=counts, stats=stats,
                    nav_rows=nav_rows, interrupted=interrupted, files_extra=files)


def open_video(options, settings: dict, grid, rig):
    """The VideoWriter of --video at the ERP size, its spherical metadata from the settings."""
    from openpano_ros import __version__
    from openpano_ros.cli.replay.spherical_mp4 import SphericalInfo
    from openpano_ros.cli.replay.video import VideoWriter
    info = SphericalInfo(software=f'openpano_ros {__version__} ({settings["method"]})',
                         vertical_span_deg=float(settings['vertical_span_deg']), source_count=len(rig.cameras),
                         width=grid.width, height=grid.height)
    return VideoWriter(options, grid.width, grid.height, info)


def finish_video(video, nav, settings: dict, args: argparse.Namespace, bag: Path) -> dict:
    """The frames' CSV (navigation per frame) and the GPX of --video; returns the video's statistics."""
    from openpano_ros.cli.replay.video import frames_csv_path, gpx_path, write_frames_csv, write_gpx
    summary = video.summary()
    if not video.stats.frames:
        return summary
    pose_at = None
    if nav is None:  # the bag's own poses (nav_bridge's /pano/nav/pose), as the replay used them
        mounting = mounting_from_setting(settings['rig_mounting'], 'rig_mounting')
        track, _ = bag_io.read_pose_track(bag, settings['pose_topic'], mounting)

        def bag_pose_at(stamp_ns: int):
            pose = track.at(stamp_ns)
            if pose is None:
                return None
            quaternion, position = mounting.flu_pose(pose)
            return position, quaternion

        pose_at = bag_pose_at
    summary['frames_with_pose'] = write_frames_csv(frames_csv_path(video.options.path), video.stats.records, nav,
                                                   pose_at)
    if video.options.gpx:
        summary['gpx_points'] = write_gpx(gpx_path(video.options.path), nav, sequence_name(bag))
    return summary
