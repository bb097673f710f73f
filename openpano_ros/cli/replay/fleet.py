"""A folder of bags at fleet scale: job records, ``--resume``, the memory a bag needs, and Ray as the engine.

``openpano replay bags/ --calib C --out OUT [--video V | --export E ...] --engine ray [--address ADDR]``
runs one Ray task per bag (``ray.init(address=ADDR)``; without an address a local Ray instance of
``--ray-cpus`` CPUs). Every task declares its resources: ``--task-cpus`` (default: the
``render_threads`` setting, the threads one render uses) and ``--task-memory`` (default:
`memory_estimate_mb`). The outputs go where the options point; on a cluster that is a path every
node sees (a shared file system), and openpano_ros (``pip install openpano_ros[cluster]``) is
installed on every node. A bag that fails is reported and the others finish.

Job records: ``<root>/<bag name>.job.json`` (``root``: ``--out``, else ``--export``, ``--video``,
``--png-dir``) say, for each bag of a folder run and for both engines, its state (``running``,
``complete``, ``failed``: the bag itself could not be replayed, ``interrupted``, ``lost``: the
process or node died), the bag's identity (size and modification time of its files), the outputs
planned for it and the statistics. With ``--resume`` a re-run skips the complete bags (same
identity, outputs present) and the failed ones whose bag did not change (``--retry-failed`` runs
them again); for any other bag the outputs its record lists are removed before it runs again.

The memory a bag's task declares (`memory_estimate_mb`) is the stitcher's memory model
(core.pipeline.memory_model: projection bank, method tables, groups in flight, job processes) plus
what a replay process adds to it, fitted to the peak RSS of whole replay process trees measured on
the project's machine (docs/benchmarks.md, 2026-12-23):

    process base     270 MiB  interpreter, NumPy / OpenCV / numba / rosbags / PyAV imports
    + job banks      the projection bank once more in each job process (job_runner 'process')
    + read-ahead     8 camera groups (the feed's queue, the bag reader's decoded chunk)
    + writer queue   4 ERPs (RGB), and 4 camera groups more with --export-raw
    + encoder        100 frames x ERP pixels x 1.5 B (x264/x265 look-ahead and references, yuv420p)
    x 1.25 margin
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import sys
import time
from pathlib import Path

from openpano_ros.cli.replay.options import sequence_name, video_path
from openpano_ros.cli.replay.report import eta_text, progress_bar, redraw_line

ENGINES = ('local', 'ray')
JOB_FORMAT = 'openpano_replay_job/1'
COMPLETE, FAILED, RUNNING, INTERRUPTED, LOST = 'complete', 'failed', 'running', 'interrupted', 'lost'
PROCESS_BASE_MIB = 270
READ_AHEAD_GROUPS, WRITER_QUEUE = 8, 4
ENCODER_FRAMES = 100
MARGIN = 1.25


# -- the memory a bag needs
def memory_estimate_mb(settings: dict, rig, video: bool = False, raw_export: bool = False) -> float:
    """Memory (MiB) one bag's replay declares: the stitcher's memory model plus the replay's own
    (see the module doc)."""
    from openpano_ros.core.pipeline.memory_model import JOB_PROCESS_BYTES, MIB, estimate_for
    need = estimate_for(settings, rig)
    processes = round(need.job_processes / JOB_PROCESS_BYTES) if JOB_PROCESS_BYTES else 0
    stitcher = need.total + processes * need.bank  # each job process builds its own projection bank
    erp_px = int(settings['erp_width']) * int(settings['erp_height'])
    group = sum(int(c.width) * int(c.height) * 3 for c in rig.cameras)
    replay = (READ_AHEAD_GROUPS + (WRITER_QUEUE if raw_export else 0)) * group + WRITER_QUEUE * erp_px * 3
    encoder = ENCODER_FRAMES * erp_px * 1.5 if video else 0
    return MARGIN * (PROCESS_BASE_MIB + (stitcher + replay + encoder) / MIB)


def bag_memory_mb(args: argparse.Namespace) -> float:
    """`memory_estimate_mb` of a replay's options."""
    from openpano_ros.cli.replay.options import resolve_settings
    from openpano_ros.core.pipeline.assembly import load_rig
    settings = resolve_settings(args)
    _, rig = load_rig(settings)
    return memory_estimate_mb(settings, rig, getattr(args, 'video', None) is not None,
                              bool(args.export and args.export_raw))


# -- job records
def output_root(args: argparse.Namespace) -> Path:
    """Where a folder run keeps its statistics and job records."""
    for value in (args.out, args.export, args.video, args.png_dir):
        if value:
            return Path(value)
    raise ValueError('no output: give --out OUTPUT_DIR, --video DIR, --export DIR or --png-dir DIR')


def job_path(root: Path, name: str) -> Path:
    return root / f'{name}.job.json'


def bag_identity(bag: Path) -> dict:
    """Size and modification time of a bag's files (a changed bag is replayed again)."""
    bag = Path(bag)
    files = [bag] if bag.is_file() else sorted(p for p in bag.rglob('*') if p.is_file())
    return {'files': len(files), 'size_bytes': sum(p.stat().st_size for p in files),
            'mtime_ns': max((p.stat().st_mtime_ns for p in files), default=0)}


def planned_outputs(sub: argparse.Namespace) -> list[str]:
    """Everything a bag's replay may create (what --resume removes before running it again)."""
    bag = Path(sub.input)
    paths = [sub.out, sub.stats, sub.png_dir]
    if sub.export:
        paths.append(str(Path(sub.export) / sequence_name(bag)))
    video = video_path(sub, bag)
    if video is not None:
        from openpano_ros.cli.replay.video import frames_csv_path, gpx_path
        paths += [str(video), str(frames_csv_path(video)), str(gpx_path(video))]
    return [os.path.abspath(p) for p in paths if p]


def read_job(path: Path) -> dict | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get('format') == JOB_FORMAT else None


def write_job(path: Path, record: dict) -> None:
    from openpano_ros.cli.export import dump_json
    path.parent.mkdir(parents=True, exist_ok=True)
    dump_json(path, {'format': JOB_FORMAT, **record})


def output_folders(args: argparse.Namespace) -> list[Path]:
    """The folders a folder run writes into (what --resume may clear things from)."""
    return [Path(os.path.abspath(v)) for v in (args.out, args.export, args.video, args.png_dir) if v]


def _remove(path: str, folders: list[Path]) -> None:
    target = Path(os.path.abspath(path))
    if not any(target != folder and target.is_relative_to(folder) for folder in folders):
        return  # a record naming something outside this run's output folders is not acted on
    if target.is_dir() and not target.is_symlink():
        shutil.rmtree(target)
    elif target.exists() or target.is_symlink():
        target.unlink()


class Plan:
    """Which bags of a folder run: `run` (per-bag args), `skipped` ((bag, why, record))."""

    def __init__(self) -> None:
        self.run: list[argparse.Namespace] = []
        self.skipped: list[tuple[str, str, dict]] = []


def plan(args: argparse.Namespace, subs: list[argparse.Namespace], root: Path) -> Plan:
    """Sort the bags into those to run and those --resume skips; clears what an unfinished run left."""
    result = Plan()
    for sub in subs:
        name = sequence_name(Path(sub.input))
        record = read_job(job_path(root, name)) if args.resume else None
        identity = bag_identity(Path(sub.input))
        if record is not None:
            same = record.get('identity') == identity
            status = record.get('status')
            outputs_there = all(Path(p).exists() for p in record.get('outputs_written', []))
            if status == COMPLETE and same and outputs_there:
                result.skipped.append((sub.input, 'complete', record))
                continue
            if status == FAILED and same and not args.retry_failed:
                result.skipped.append((sub.input, f'failed before: {record.get("error")}', record))
                continue
            for path in record.get('outputs', []):  # what the unfinished (or outdated) run left
                _remove(path, output_folders(args))
        sub._identity = identity
        result.run.append(sub)
    return result


def start_record(root: Path, sub: argparse.Namespace, engine: str) -> None:
    write_job(job_path(root, sequence_name(Path(sub.input))), {
        'bag': str(Path(sub.input).resolve()), 'status': RUNNING, 'engine': engine,
        'identity': getattr(sub, '_identity', None) or bag_identity(Path(sub.input)),
        'outputs': planned_outputs(sub), 'started_utc': _utc(), 'host': socket.gethostname()})


def finish_record(root: Path, sub: argparse.Namespace, rc: int, message: str, stats: dict | None,
                  lost: bool = False, elapsed_s: float | None = None) -> None:
    path = job_path(root, sequence_name(Path(sub.input)))
    record = read_job(path) or {}
    status = COMPLETE if rc == 0 else INTERRUPTED if rc == 130 else LOST if lost else FAILED
    outputs = planned_outputs(sub)
    record.update({'status': status, 'rc': rc, 'error': message or None, 'finished_utc': _utc(),
                   'elapsed_s': elapsed_s, 'outputs': outputs,
                   'outputs_written': [p for p in outputs if Path(p).exists()],
                   'erp_written': (stats or {}).get('groups', {}).get('written')})
    record.pop('format', None)
    write_job(path, record)


def _utc() -> str:
    return time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())


# -- one display for the folder
class FolderProgress:
    """One stderr line for a folder run: bags done / total, running, failed, groups, ETA."""

    def __init__(self, total_bags: int, enabled: bool, stream=None) -> None:
        self.total, self.enabled = total_bags, enabled
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self.done = self.failed = 0
        self.running: dict[str, tuple[int, int]] = {}  # bag -> (groups done, groups total)
        self.groups_finished = 0
        self._last = 0.0
        self._shown = False

    def update(self, bag: str, done: int, total: int) -> None:
        self.running[bag] = (done, total)
        self.draw()

    def finished(self, bag: str, ok: bool, groups: int, line: str) -> None:
        self.running.pop(bag, None)
        self.done += 1
        self.failed += not ok
        self.groups_finished += groups
        self.clear()
        print(line, flush=True)
        self.draw(force=True)

    def draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.5:
            return
        self._last = now
        groups = self.groups_finished + sum(d for d, _ in self.running.values())
        elapsed = now - self.start
        frac = (self.done + sum(d / t for d, t in self.running.values() if t)) / max(self.total, 1)
        eta = elapsed * (1 - frac) / frac if frac > 0 else float('nan')
        redraw_line(self.stream, f'replay {progress_bar(frac)} {self.done}/{self.total} bags, '
                                 f'{len(self.running)} running, {self.failed} failed, {groups} groups '
                                 f'{groups / elapsed if elapsed > 0 else 0:5.1f} Hz ETA {eta_text(eta)}')
        self._shown = True

    def clear(self) -> None:
        if self.enabled and self._shown:
            redraw_line(self.stream, '')
            self._shown = False

    def close(self) -> None:
        if self.enabled and self._shown:
            self.draw(force=True)
            self.stream.write('\n')
            self.stream.flush()


# -- Ray
def run_one(args: argparse.Namespace) -> tuple[str, int, str, dict | None]:
    """One bag's replay: (bag, rc, message, stats); an error of the bag is its message."""
    from openpano_ros.cli.replay.single import replay_bag
    try:
        rc, message = replay_bag(args), ''
    except Exception as exc:
        rc = 2
        message = str(exc) if isinstance(exc, (ValueError, OSError, KeyError)) else f'{type(exc).__name__}: {exc}'
    except KeyboardInterrupt:
        rc, message = 130, 'interrupted'
    return args.input, rc, message, getattr(args, '_stats', None)


def _task(sub: argparse.Namespace, board) -> tuple[str, int, str, dict | None]:
    """The body of a Ray task: one bag, its progress told to the driver's board actor."""
    if board is not None:
        bag = sub.input
        sub.progress_hook = lambda done, total: board.update.remote(bag, done, total)
    return run_one(sub)


class _Board:
    """A Ray actor: the running bags' progress, read by the driver for the single display."""

    def __init__(self) -> None:
        self.state: dict[str, tuple[int, int]] = {}

    def update(self, bag: str, done: int, total: int) -> None:
        self.state[bag] = (done, total)

    def snapshot(self) -> dict:
        return dict(self.state)


def require_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("--engine ray needs Ray: pip install 'openpano_ros[cluster]' (or pip install ray)") \
            from None
    return ray


def task_resources(args: argparse.Namespace, sub: argparse.Namespace) -> tuple[float, float]:
    """(CPUs, memory MB) one bag's task declares."""
    from openpano_ros.cli.replay.options import resolve_settings
    cpus = args.task_cpus if args.task_cpus else float(resolve_settings(sub)['render_threads'])
    memory = args.task_memory if args.task_memory else bag_memory_mb(sub)
    if not cpus > 0 or not memory > 0:
        raise ValueError(f'--task-cpus and --task-memory must be > 0, got {cpus}, {memory}')
    return cpus, memory


def _check_feasible(ray, cpus: float, memory_mb: float) -> None:
    nodes = [n.get('Resources', {}) for n in ray.nodes() if n.get('Alive')]
    if not nodes:
        return
    if not any(r.get('CPU', 0) >= cpus and r.get('memory', 0) >= memory_mb * 2**20 for r in nodes):
        best_cpu = max(r.get('CPU', 0) for r in nodes)
        best_mem = max(r.get('memory', 0) for r in nodes) / 2**20
        raise ValueError(f'no Ray node can take a bag: each task needs {cpus:g} CPUs and {memory_mb:.0f} MB; the '
                         f'largest node offers {best_cpu:g} CPUs and {best_mem:.0f} MB (--task-cpus, --task-memory)')


def run_ray(args: argparse.Namespace, subs: list[argparse.Namespace], root: Path,
            display: FolderProgress, report) -> list[tuple]:
    """One Ray task per bag; `report(sub, result, elapsed)` after each. Returns the results."""
    ray = require_ray()
    started = False
    if not ray.is_initialized():
        kwargs = {'address': args.address} if args.address else {'num_cpus': args.ray_cpus}
        ray.init(**{k: v for k, v in kwargs.items() if v is not None}, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
        started = True
    try:
        resources = [task_resources(args, sub) for sub in subs]
        for cpus, memory in set(resources):
            _check_feasible(ray, cpus, memory)
        board = ray.remote(num_cpus=0)(_Board).remote()
        task = ray.remote(max_retries=0)(_task)
        pending, starts = {}, {}
        for sub, (cpus, memory) in zip(subs, resources):
            start_record(root, sub, 'ray')
            ref = task.options(num_cpus=cpus, memory=int(memory * 2**20), name=f'replay {Path(sub.input).name}'
                               ).remote(sub, board)
            pending[ref], starts[ref] = sub, time.monotonic()
        results = []
        print(f'replay {len(subs)} bags on Ray ({", ".join(f"{c:g} CPUs, {m:.0f} MB" for c, m in set(resources))} '
              f'per task) -> {root}', flush=True)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
                try:
                    # ray's stubs: get() of one ref is typed as a list; it is the value (the board's dict)
                    snapshot: dict = ray.get(board.snapshot.remote(), timeout=5)  # pyright: ignore[reportAssignmentType]
                    for bag, (done, total) in snapshot.items():
                        if bag in {s.input for s in pending.values()}:
                            display.update(bag, done, total)
                except Exception:
                    pass
                for ref in ready:
                    sub = pending.pop(ref)
                    lost = False
                    try:
                        result = ray.get(ref)
                    except Exception as exc:  # the worker or its node died, or Ray failed the task
                        result, lost = (sub.input, 2, f'Ray task failed: {type(exc).__name__}: {exc}', None), True
                    report(sub, result, time.monotonic() - starts[ref], lost)
                    results.append(result)
        except KeyboardInterrupt:  # running replays get KeyboardInterrupt: they close their outputs
            for ref in pending:
                ray.cancel(ref)
            for ref, sub in pending.items():
                try:
                    result = ray.get(ref, timeout=60)
                except Exception:
                    result = (sub.input, 130, 'interrupted', None)
                report(sub, result, time.monotonic() - starts[ref], False)
                results.append(result)
            raise
        return results
    finally:
        if started:
            ray.shutdown()


def describe_skips(skipped: list[tuple[str, str, dict]]) -> None:
    for bag, why, _ in skipped:
        print(f'skip {Path(bag).name}: {why}', flush=True)

