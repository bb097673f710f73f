"""A folder of bags: one process per bag, at most --jobs at a time; Ctrl-C is forwarded once."""
from __future__ import annotations

import argparse
import multiprocessing
import os
import queue
import signal
import sys
from pathlib import Path

from openpano_ros.cli.replay.single import StopSignals, replay_bag


def child(args: argparse.Namespace, results) -> None:
    """One bag in its own process; reports (bag, rc, message, stats)."""
    try:
        os.setpgrp()  # a terminal's Ctrl-C reaches the parent only, which forwards one SIGINT
    except OSError:
        pass
    try:
        rc, message = replay_bag(args), ''
    except Exception as exc:
        rc = 2
        message = str(exc) if isinstance(exc, (ValueError, OSError, KeyError)) else f'{type(exc).__name__}: {exc}'
    except KeyboardInterrupt:
        rc, message = 130, 'interrupted'
    results.put((args.input, rc, message, getattr(args, '_stats', None)))


def per_bag_args(args: argparse.Namespace, bag: Path) -> argparse.Namespace:
    name = bag.stem if bag.is_file() else bag.name
    sub = argparse.Namespace(**vars(args))
    sub.input, sub.out, sub.quiet, sub.no_progress = str(bag), str(Path(args.out) / name), True, True
    sub.stats = str(Path(args.out) / f'{name}.stats.json')
    if args.png_dir:
        sub.png_dir = str(Path(args.png_dir) / name)
    if args.mavlink:
        logs = [p for p in (Path(args.mavlink) / f'{name}{ext}' for ext in ('.tlog', '.bin', '.BIN')) if p.is_file()]
        sub.mavlink = str(logs[0]) if logs else None
    return sub


def replay_folder(args: argparse.Namespace, bags: list[Path]) -> int:
    """Replay every bag of a folder, one process per bag, at most --jobs at a time."""
    if args.mavlink and not Path(args.mavlink).is_dir():
        raise ValueError('for a folder of bags, --mavlink must be a folder of <bag name>.tlog / .bin logs')
    Path(args.out).mkdir(parents=True, exist_ok=True)
    jobs = args.jobs or os.cpu_count() or 1
    ctx = multiprocessing.get_context('spawn')
    results = ctx.Queue()
    pending = [per_bag_args(args, bag) for bag in bags]
    for sub in pending:
        if args.mavlink and sub.mavlink is None:
            print(f'openpano replay: warning: no MAVLink log for {sub.input} in {args.mavlink}', file=sys.stderr)
    running: dict[str, multiprocessing.Process] = {}
    done: list[tuple] = []
    stop = StopSignals()
    stop.install()
    forwarded = False
    print(f'replay {len(bags)} bags from {args.input} with {min(jobs, len(bags))} processes -> {args.out}')
    try:
        while pending or running:
            if stop.event.is_set() and not forwarded:  # Ctrl-C: every running replay closes its bag
                forwarded = True
                for proc in running.values():
                    if proc.is_alive() and proc.pid:
                        os.kill(proc.pid, signal.SIGINT)
            while pending and len(running) < jobs and not stop.event.is_set():
                sub = pending.pop(0)
                proc = ctx.Process(target=child, args=(sub, results), name=f'replay-{Path(sub.input).name}')
                proc.start()
                running[sub.input] = proc
            if not running:
                break
            try:
                bag, rc, message, stats = results.get(timeout=0.2)
            except queue.Empty:
                for bag, proc in list(running.items()):  # a child that died without reporting
                    if proc.exitcode is not None:
                        proc.join()
                        del running[bag]
                        done.append((bag, 2, f'process exited with code {proc.exitcode}', None))
                        print(f'[{len(done)}/{len(bags)}] {bag}: error: process exited with code {proc.exitcode}')
                continue
            proc = running.pop(bag, None)
            if proc is not None:
                proc.join()
            done.append((bag, rc, message, stats))
            text = (f'{stats["groups"]["written"]} ERPs, {stats["groups"]["incomplete"]} incomplete, '
                    f'{stats["errors"]["count"]} errors, drop {stats["drop_percent"]:.1f} %'
                    if stats else '')
            status = 'ok' if rc == 0 else 'interrupted' if rc == 130 else f'error: {message}'
            print(f'[{len(done)}/{len(bags)}] {Path(bag).name}: {status}' + (f' ({text})' if text else ''), flush=True)
    finally:
        stop.restore()
        for proc in running.values():  # only after a second Ctrl-C
            if proc.is_alive() and proc.pid:
                os.kill(proc.pid, signal.SIGINT)
            proc.join()
    interrupted = stop.event.is_set()
    summary = {'input': args.input, 'output': args.out, 'bags': [
        {'bag': bag, 'rc': rc, 'error': message or None, 'stats': stats} for bag, rc, message, stats in done]}
    if args.stats:
        from openpano_ros.cli.export import dump_json
        dump_json(Path(args.stats), summary)
    if interrupted:
        print(f'openpano replay: interrupted after {len(done)} of {len(bags)} bags', file=sys.stderr)
        return 130
    failed = [d for d in done if d[1] != 0]
    if failed:
        print(f'openpano replay: {len(failed)} of {len(bags)} bags failed', file=sys.stderr)
        return 2
    return 0
