"""A folder of bags: `--engine local` (default) runs one process per bag, at most --jobs at a time, Ctrl-C
forwarded once; `--engine ray` one Ray task per bag (fleet.run_ray). Both keep a job record per bag
(fleet: `--resume`) and end with one summary."""
from __future__ import annotations

import argparse
import multiprocessing
import os
import queue
import signal
import sys
import time
from multiprocessing.process import BaseProcess
from pathlib import Path

from openpano_ros.cli.replay import fleet
from openpano_ros.cli.replay.options import sequence_name
from openpano_ros.cli.replay.single import StopSignals


def child(args: argparse.Namespace, results) -> None:
    """One bag in its own process; reports (bag, rc, message, stats)."""
    try:
        os.setpgrp()  # a terminal's Ctrl-C reaches the parent only, which forwards one SIGINT
    except OSError:
        pass
    results.put(fleet.run_one(args))


class ProgressHook:
    """A child's replay progress, told to the parent's single display through a queue (picklable)."""

    def __init__(self, channel, bag: str) -> None:
        self.channel, self.bag = channel, bag

    def __call__(self, done: int, total: int) -> None:
        try:
            self.channel.put_nowait((self.bag, done, total))
        except Exception:  # a full or closed queue: progress is only for the display
            pass


def per_bag_args(args: argparse.Namespace, bag: Path) -> argparse.Namespace:
    name = sequence_name(bag)
    root = fleet.output_root(args)
    sub = argparse.Namespace(**vars(args))
    sub.input, sub.quiet, sub.no_progress = str(bag), True, True
    sub.out = str(Path(args.out) / name) if args.out else None
    sub.stats = str(root / f'{name}.stats.json')
    if args.png_dir:
        sub.png_dir = str(Path(args.png_dir) / name)
    if args.video:  # a folder of videos; a bare --video goes into the export's sequence
        sub.video = str(Path(args.video) / f'{name}.mp4')
    if args.mavlink:
        logs = [p for p in (Path(args.mavlink) / f'{name}{ext}' for ext in ('.tlog', '.bin', '.BIN')) if p.is_file()]
        sub.mavlink = str(logs[0]) if logs else None
    return sub


def _status_line(done: int, total: int, bag: str, rc: int, message: str, stats: dict | None) -> str:
    text = (f'{stats["groups"]["written"]} ERPs, {stats["groups"]["incomplete"]} incomplete, '
            f'{stats["errors"]["count"]} errors, drop {stats["drop_percent"]:.1f} %'
            if stats else '')
    status = 'ok' if rc == 0 else 'interrupted' if rc == 130 else f'error: {message}'
    return f'[{done}/{total}] {Path(bag).name}: {status}' + (f' ({text})' if text else '')


def replay_folder(args: argparse.Namespace, bags: list[Path]) -> int:
    """Replay every bag of a folder with the chosen engine; returns the exit code."""
    if args.mavlink and not Path(args.mavlink).is_dir():
        raise ValueError('for a folder of bags, --mavlink must be a folder of <bag name>.tlog / .bin logs')
    if args.video and Path(args.video).suffix.lower() in ('.mp4', '.m4v', '.mov'):
        raise ValueError(f'for a folder of bags, --video is a folder of <bag name>.mp4, not {args.video}')
    engine = getattr(args, 'engine', 'local')
    if engine == 'ray':
        fleet.require_ray()
    root = fleet.output_root(args)
    for folder in (args.out, args.video, args.export, args.png_dir):
        if folder:
            Path(folder).mkdir(parents=True, exist_ok=True)
    subs = [per_bag_args(args, bag) for bag in bags]
    for sub in subs:
        if args.mavlink and sub.mavlink is None:
            print(f'openpano replay: warning: no MAVLink log for {sub.input} in {args.mavlink}', file=sys.stderr)
    work = fleet.plan(args, subs, root)
    fleet.describe_skips(work.skipped)
    display = fleet.FolderProgress(len(work.run), not args.no_progress and (args.progress or sys.stderr.isatty()))
    done: list[tuple] = []

    def report(sub, result, elapsed: float, lost: bool = False) -> None:
        bag, rc, message, stats = result
        fleet.finish_record(root, sub, rc, message, stats, lost=lost, elapsed_s=elapsed)
        done.append(result)
        display.finished(bag, rc == 0, (stats or {}).get('groups', {}).get('written') or 0,
                         _status_line(len(done), len(work.run), bag, rc, message, stats))

    start = time.monotonic()
    interrupted = False
    try:
        if not work.run:
            print(f'replay {len(bags)} bags from {args.input}: nothing to do ({len(work.skipped)} skipped)')
        elif engine == 'ray':
            try:
                fleet.run_ray(args, work.run, root, display, report)
            except KeyboardInterrupt:
                interrupted = True
        else:
            interrupted = _run_local(args, work.run, root, display, report)
    finally:
        display.close()
    wall = time.monotonic() - start
    summary = {'input': args.input, 'output': str(root), 'engine': engine, 'wall_s': wall,
               'bags': [{'bag': bag, 'rc': rc, 'error': message or None, 'stats': stats}
                        for bag, rc, message, stats in done],
               'skipped': [{'bag': bag, 'why': why, 'status': record.get('status')}
                           for bag, why, record in work.skipped]}
    if args.stats:
        from openpano_ros.cli.export import dump_json
        dump_json(Path(args.stats), summary)
    if interrupted:
        print(f'openpano replay: interrupted after {len(done)} of {len(work.run)} bags', file=sys.stderr)
        return 130
    failed = [d for d in done if d[1] != 0]
    failed_before = [s for s in work.skipped if s[2].get('status') == fleet.FAILED]
    if failed or failed_before:
        before = (f' ({len(failed_before)} in an earlier run, skipped: --retry-failed runs them again)'
                  if failed_before else '')
        print(f'openpano replay: {len(failed) + len(failed_before)} of {len(bags)} bags failed{before}',
              file=sys.stderr)
        return 2
    return 0


def _run_local(args: argparse.Namespace, subs: list[argparse.Namespace], root: Path, display, report) -> bool:
    """One process per bag, at most --jobs at a time; returns whether a signal stopped the run."""
    jobs = args.jobs or os.cpu_count() or 1
    ctx = multiprocessing.get_context('spawn')
    results, progress = ctx.Queue(), ctx.Queue(maxsize=1000)
    pending = list(subs)
    by_bag = {sub.input: sub for sub in subs}
    running: dict[str, BaseProcess] = {}
    starts: dict[str, float] = {}
    stop = StopSignals()
    stop.install()
    forwarded = False
    print(f'replay {len(subs)} bags from {args.input} with {min(jobs, len(subs))} processes -> {root}', flush=True)
    try:
        while pending or running:
            if stop.event.is_set() and not forwarded:  # Ctrl-C: every running replay closes its bag
                forwarded = True
                for proc in running.values():
                    if proc.is_alive() and proc.pid:
                        os.kill(proc.pid, signal.SIGINT)
            while pending and len(running) < jobs and not stop.event.is_set():
                sub = pending.pop(0)
                fleet.start_record(root, sub, 'local')
                sub.progress_hook = ProgressHook(progress, sub.input)
                proc = ctx.Process(target=child, args=(sub, results), name=f'replay-{Path(sub.input).name}')
                proc.start()
                running[sub.input], starts[sub.input] = proc, time.monotonic()
            if not running:
                break
            try:
                while True:
                    bag, done, total = progress.get_nowait()
                    if bag in running:
                        display.update(bag, done, total)
            except queue.Empty:
                pass
            try:
                result = results.get(timeout=0.2)
            except queue.Empty:
                for bag, proc in list(running.items()):  # a child that died without reporting
                    if proc.exitcode is not None:
                        proc.join()
                        del running[bag]
                        report(by_bag[bag], (bag, 2, f'process exited with code {proc.exitcode}', None),
                               time.monotonic() - starts[bag], True)
                continue
            proc = running.pop(result[0], None)
            if proc is not None:
                proc.join()
            report(by_bag[result[0]], result, time.monotonic() - starts[result[0]])
    finally:
        stop.restore()
        for proc in running.values():  # only after a second Ctrl-C
            if proc.is_alive() and proc.pid:
                os.kill(proc.pid, signal.SIGINT)
            proc.join()
    return stop.event.is_set()
