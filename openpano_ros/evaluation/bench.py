"""`openpano bench`: projection-bank build time, per-group latency of each method with the state
worker running, the Fixed Feather standalone render, the external baselines (`core.baselines`)
composing the same 30 m layers in the same run with their latency ratio to `ours`, how latency
grows with the ERP size (`--sizes`), and the scheduled pipeline fed at a fixed rate (output rate,
drops, latency)."""
from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Sequence

import numpy as np

from openpano_ros.core.formation.feather import FixedFeather
from openpano_ros.core.formation.methods import METHODS
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.pipeline.assembly import assemble, load_rig
from openpano_ros.core.pipeline.scheduler import JOB_RUNNERS, Group, ScheduledStitcher
from openpano_ros.core.pipeline.settings import read_params_file, resolve
from openpano_ros.evaluation.baselines import BASELINES, BaselineUnavailable, make_baseline
from openpano_ros.evaluation.synthetic import SceneConfig, load_or_render_sequence


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser('bench', help='time the bank, every method and the paced pipeline')
    parser.add_argument('--calib', default=None,
                        help='Kalibr camchain (default: the config\'s, else the installed rig)')
    parser.add_argument('--config', help='stitcher params file (every stitcher parameter; default: the table)')
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=list(METHODS))
    parser.add_argument('--scene', default='near', choices=['near', 'far'])
    parser.add_argument('--groups', type=int, default=20, help='distinct synthetic groups (cycled)')
    parser.add_argument('--renders', type=int, default=60, help='unpaced groups per method')
    parser.add_argument('--paced', nargs='*', default=['fixed_feather', 'ours'],
                        help='methods for the paced run (none to skip)')
    parser.add_argument('--rate', type=float, default=20.0, help='paced input rate (Hz)')
    parser.add_argument('--radius-every', type=int, default=5, help='paced run: radius job every N groups (paper: 5)')
    parser.add_argument('--job-runners', nargs='+', default=['process', 'thread'], choices=list(JOB_RUNNERS),
                        help='where state jobs compute in the paced runs (each is run; the first also for '
                             'the unpaced latencies)')
    parser.add_argument('--warmup', type=float, default=10.0, help='paced run: first seconds not scored (paper: 10)')
    parser.add_argument('--seconds', type=float, default=60.0, help='paced run length per method')
    parser.add_argument('--feather-renders', type=int, default=50, help='Fixed Feather standalone renders')
    parser.add_argument('--baselines', nargs='*', default=list(BASELINES), choices=list(BASELINES),
                        help='external baselines timed in the same run (none to skip)')
    parser.add_argument('--baseline-renders', type=int, default=5, help='renders per external baseline')
    parser.add_argument('--sizes', nargs='*', default=['640x320', '1280x640', '2560x1280'],
                        help='ERP sizes WxH for the scaling table (none to skip)')
    parser.add_argument('--size-renders', type=int, default=10,
                        help='unpaced groups per method and size (halved above 1280x640)')
    parser.set_defaults(func=run)


def percentiles_ms(values: Sequence[float]) -> tuple[float, float]:
    return float(np.median(values) * 1e3), float(np.percentile(values, 95) * 1e3)


def unpaced_latencies(stitcher: ScheduledStitcher, groups, count: int) -> list[float]:
    """Per-group time from hand-over to finished ERP, worker thread running."""
    latencies = []
    for k in range(count):
        source = groups[k % len(groups)]
        output = stitcher.process(Group(source.stamp_ns + k, source.images))
        latencies.append(output.latency_s)
    return latencies


def paced_run(stitcher: ScheduledStitcher, groups, rate: float, seconds: float, warmup: float = 10.0) -> dict:
    """Feed groups at `rate` Hz from a thread, render on this one, and measure the groups that
    arrive after the first `warmup` seconds (excluded as in the paper's replay protocol)."""
    period = 1.0 / rate
    n_warm, n_total = int(round(warmup * rate)), int(round((warmup + seconds) * rate))
    window: dict[str, float] = {}
    done = threading.Event()

    def feed() -> None:
        start = time.monotonic()
        for k in range(n_total):
            delay = start + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if k == n_warm:
                window['start'] = time.monotonic()
            source = groups[k % len(groups)]
            stitcher.submit(Group(source.stamp_ns + k, source.images))
        window['end'] = time.monotonic()
        done.set()

    feeder = threading.Thread(target=feed, name='openpano-bench-feed')
    feeder.start()
    outputs = []
    while not (done.is_set() and len(stitcher.queue) == 0):
        output = stitcher.process_next(timeout=0.05)
        if output is not None:
            outputs.append(output)
    feeder.join()
    scored = [o for o in outputs if o.group.arrival >= window['start']]
    n_input = n_total - n_warm
    completed = [o.completed for o in scored]
    span = completed[-1] - completed[0] if len(completed) > 1 else float('nan')
    median, p95 = percentiles_ms([o.latency_s for o in scored])
    render_median, render_p95 = percentiles_ms([o.processing_s for o in scored])
    return {'input_hz': n_input / (window['end'] - window['start']), 'output_hz': (len(scored) - 1) / span,
            'drop_percent': 100 * (n_input - len(scored)) / n_input,
            'late': sum(o.latency_s > stitcher.late_after_s for o in scored), 'median_ms': median, 'p95_ms': p95,
            'render_median_ms': render_median, 'render_p95_ms': render_p95}


def parse_size(text: str) -> ErpGrid:
    try:
        width, height = (int(v) for v in text.lower().split('x'))
    except ValueError:
        raise ValueError(f'ERP size must be WxH (e.g. 1280x640), got {text!r}') from None
    return ErpGrid(width, height)


def method_latency(settings: dict, bank: ProjectionBank, name: str, groups, count: int,
                   job_runner: str = 'thread') -> tuple[float, float]:
    pipeline = assemble({**settings, 'method': name, 'job_runner': job_runner}, rig=bank.rig, bank=bank)
    try:
        return percentiles_ms(unpaced_latencies(pipeline.scheduler, groups, count))
    finally:
        pipeline.close()


def render_ms(render, groups, count: int) -> tuple[float, float]:
    """Median / P95 ms of `render(images)` over `count` groups (cycled)."""
    times = []
    for k in range(count):
        start = time.perf_counter()
        render(groups[k % len(groups)].images)
        times.append(time.perf_counter() - start)
    return percentiles_ms(times)


def feather_render_ms(bank: ProjectionBank, groups, count: int) -> tuple[float, float]:
    """Fixed Feather's standalone render (four remaps + fixed-point weighted sum), no scheduler."""
    feather = FixedFeather(bank)
    feather.render(groups[0].images)  # buffers
    return render_ms(feather.render, groups, count)


def baseline_latency(bank: ProjectionBank, name: str, groups, count: int) -> tuple[float, float] | str:
    """Median / P95 ms of one external baseline composing the 30 m layers, or why it was skipped."""
    try:
        composer = make_baseline(name, bank)
    except BaselineUnavailable as exc:
        return f'skipped: {exc}'
    try:
        return render_ms(composer.render, groups, count)
    except Exception as exc:  # noqa: BLE001 (reported, the bench goes on)
        return f'failed: {type(exc).__name__}: {exc}'
    finally:
        getattr(composer, 'close', lambda: None)()


def size_scaling(settings: dict, rig, groups, methods, sizes, renders: int,
                 reference: ProjectionBank | None = None, job_runner: str = 'thread') -> list[str]:
    """Per ERP size: bank build time and each method's median latency, relative to the smallest size."""
    lines, first = [], {}
    for text in sizes:
        grid = parse_size(text)
        start = time.perf_counter()
        bank = reference if reference is not None and reference.grid == grid else ProjectionBank(rig, grid)
        built = time.perf_counter() - start
        count = renders if grid.width * grid.height <= 1280 * 640 else max(3, renders // 2)
        cells = []
        for name in methods:
            sized = {**settings, 'erp_width': grid.width, 'erp_height': grid.height}
            median, _ = method_latency(sized, bank, name, groups, count, job_runner)
            first.setdefault(name, median)
            cells.append(f'{name} {median:7.1f} ms (x{median / first[name]:.2f})')
        lines.append(f'  {grid.width:5d}x{grid.height:<5d} bank {built:5.1f} s  ' + '  '.join(cells))
        del bank
    return lines


def run(args: argparse.Namespace) -> int:
    settings = resolve({**(read_params_file(args.config) if args.config else {}),
                        **({'calib': args.calib} if args.calib else {}), 'radius_every': args.radius_every}, 'bench')
    _, rig = load_rig(settings)
    grid = ErpGrid(settings['erp_width'], settings['erp_height'], np.radians(settings['vertical_span_deg']))
    start = time.perf_counter()
    bank = ProjectionBank(rig, grid)
    print(f'projection bank: {len(rig)} cameras x {len(bank.radii)} radii at {grid.width}x{grid.height} '
          f'built in {time.perf_counter() - start:.2f} s')
    groups = load_or_render_sequence(rig, SceneConfig(kind=args.scene), args.groups)
    size = groups[0].images[0].shape
    print(f'input: {len(groups)} synthetic {args.scene}-field groups of {len(rig)} x {size[1]}x{size[0]} RGB')
    print(f'\nper-group latency, unpaced, state jobs running ({args.job_runners[0]}, {args.renders} groups):')
    baseline = None
    medians: dict[str, float] = {}
    for name in args.methods:
        median, p95 = method_latency(settings, bank, name, groups, args.renders, args.job_runners[0])
        baseline = baseline or median
        medians[name] = median
        print(f'  {name:14s} median {median:6.1f} ms  p95 {p95:6.1f} ms  x{median / baseline:.2f} vs {args.methods[0]}')
    if args.feather_renders:
        median, p95 = feather_render_ms(bank, groups, args.feather_renders)
        print(f'\nFixed Feather standalone render ({args.feather_renders} renders, {grid.width}x{grid.height} from '
              f'{len(rig)} x {size[1]}x{size[0]} RGB): median {median:.1f} ms  p95 {p95:.1f} ms (target < 12 ms)')
    if args.baselines:
        ours = medians.get('ours')
        print(f'\nexternal baselines on the same 30 m layers, same run ({args.baseline_renders} renders each):')
        for name in args.baselines:
            stats = baseline_latency(bank, name, groups, args.baseline_renders)
            if isinstance(stats, str):
                print(f'  {name:22s} {stats}')
                continue
            ratio = f'x{stats[0] / ours:.1f} vs ours' if ours else '(ours not run)'
            print(f'  {name:22s} median {stats[0]:8.1f} ms  p95 {stats[1]:8.1f} ms  {ratio}')
    if args.sizes:
        print(f'\nlatency vs ERP size (unpaced median, {args.size_renders} groups, halved above 1280x640):')
        for line in size_scaling(settings, rig, groups, args.methods, args.sizes, args.size_renders, bank,
                                 args.job_runners[0]):
            print(line)
    for name, runner in ((n, r) for n in args.paced or [] for r in args.job_runners):
        pipeline = assemble({**settings, 'method': name, 'job_runner': runner}, rig=rig, bank=bank)
        try:
            stats = paced_run(pipeline.scheduler, groups, args.rate, args.seconds, args.warmup)
        finally:
            pipeline.close()
        print(f'\npaced {args.rate:g} Hz for {args.seconds:g} s after {args.warmup:g} s warm-up, {name}, '
              f'jobs in a {runner}: input {stats["input_hz"]:.2f} Hz, '
              f'output {stats["output_hz"]:.2f} Hz, drop {stats["drop_percent"]:.2f} %, late {stats["late"]}, '
              f'latency median {stats["median_ms"]:.1f} ms p95 {stats["p95_ms"]:.1f} ms, '
              f'render median {stats["render_median_ms"]:.1f} ms p95 {stats["render_p95_ms"]:.1f} ms')
    return 0
