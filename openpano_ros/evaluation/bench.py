"""`openpano bench`: projection-bank build time, per-group latency of each method with the state
worker running and its per-stage breakdown of wall and CPU time (core.formation.runtime.stage_times,
with the node's input conversion and ERP serialization), the Fixed Feather standalone render, the external baselines
(`evaluation.baselines`) composing the same 30 m layers in the same run with their latency ratio to
`ours`, how latency grows with the ERP size (`--sizes`), and the scheduled pipeline fed at a fixed
rate (output rate, drops, latency, breakdown and the render budget's degradation counters).

Input: the synthetic scene rendered through the rig of `--calib` (default), or the first
`--groups` complete groups of a recorded bag (`--bag`, camera topics from the camchain), looped
and restamped to the wall clock. `bench` prints the report and returns its figures (`--json`, cli.bench).
Longer than most modules: the sections share their inputs, pipelines and figure helpers."""
from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import numpy as np

from openpano_ros.core.formation.methods import METHODS
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.render.feather import FixedFeather
from openpano_ros.core.formation.runtime.render_budget import budget_params
from openpano_ros.core.formation.runtime.stage_times import format_breakdown
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.pipeline.assembly import assemble, load_rig
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.scheduler import ScheduledStitcher
from openpano_ros.core.pipeline.settings import read_params_file, resolve
from openpano_ros.core.pipeline.statistics import OutputStatistics, median_p95, rate_hz
from openpano_ros.evaluation.baselines import BASELINES, BaselineUnavailable, make_baseline
from openpano_ros.ros import cdr, conversions
from openpano_ros.ros.topics import camera_topics
from openpano_ros.sim import PHOTOMETRY, load_or_render_sequence
from openpano_ros.sim.scenes import scene_config


@dataclass(frozen=True)
class BenchOptions:
    """What `bench` measures (the `openpano bench` flags, cli.bench)."""

    calib: str | None = None  # Kalibr camchain (None: the config's, else the installed rig)
    config: str | None = None  # stitcher params file
    methods: tuple[str, ...] = tuple(METHODS)
    bag: str | None = None  # recorded camera input (else the synthetic scene through the rig)
    scene: str = 'near'
    photometric: str = 'field'
    groups: int = 20  # distinct input groups (cycled)
    renders: int = 60  # unpaced groups per method
    paced: tuple[str, ...] = ('fixed_feather', 'ours', 'depth')
    rate: float = 20.0  # paced input rate (Hz)
    radius_every: int = 5
    job_runners: tuple[str, ...] = ('process', 'thread')  # the first also for the unpaced latencies
    warmup: float = 10.0  # paced: first seconds not scored
    seconds: float = 60.0  # paced run length per method
    feather_renders: int = 50
    baselines: tuple[str, ...] = tuple(BASELINES)
    baseline_renders: int = 5
    sizes: tuple[str, ...] = ('640x320', '1280x640', '2560x1280')
    size_renders: int = 10  # halved above 1280x640


@dataclass
class BenchInput:
    """Camera groups (uint8 RGB, cycled) and each image serialized as the stitcher receives it."""

    description: str
    groups: list  # objects with .stamp_ns and .images
    raw: list[list[bytes]]
    compressed: bool


def serialized(groups, encoding: str, compressed: bool) -> list[list[bytes]]:
    """Each group's images as sensor_msgs Image of `encoding` (or JPEG CompressedImage) CDR bytes."""
    if compressed:
        return [[cdr.serialize_compressed(im, 0, f'cam{i}') for i, im in enumerate(g.images)] for g in groups]
    return [[cdr.serialize_image(im, 0, f'cam{i}', encoding) for i, im in enumerate(g.images)]
            for g in groups]


def convert(raw: Sequence[bytes], compressed: bool) -> list[np.ndarray]:
    """The stitcher's input conversion of one group's serialized images (ros.nodes.stitcher._image)."""
    images = []
    for data in raw:
        if compressed:
            fields = cdr.parse_compressed(data)
            image = conversions.decode_compressed(fields.format, fields.data)
        else:
            image = conversions.msg_to_image(cdr.parse_image(data))
        images.append(np.ascontiguousarray(np.repeat(image[:, :, None], 3, axis=2)) if image.ndim == 2 else image)
    return images


def bag_groups(bag: str | Path, rig: Rig, count: int, topics: Sequence[str] = ()) -> tuple[list, str, bool]:
    """The first `count` complete groups of a bag on the rig's camera topics (ros.topics: the
    camchain's rostopic entries unless `topics`), with camera 0's encoding and whether it is compressed."""
    from openpano_ros.ros import bag_groups, bag_io
    topics = camera_topics(rig, topics)
    reader = bag_io.opened_bag(bag)
    errors: list[str] = []
    try:
        connections = bag_io.resolve_camera_connections(reader, topics, bag)
        _, _, first = next(reader.messages(connections[0]))
        msg = reader.deserialize(first, connections[0][0].msgtype)
        compressed = connections[0][0].msgtype.endswith('CompressedImage')
        encoding = 'rgb8' if compressed else msg.encoding  # pyright: ignore[reportAttributeAccessIssue]  # rosbags: object
        groups = []
        for group in bag_groups.iter_image_groups(reader, topics, connections, on_error=lambda e: errors.append(str(e)),
                                              check=lambda k, shape, topic: rig.cameras[k].check_image_shape(
                                                  shape, topic)):
            groups.append(group)
            if len(groups) >= count:
                break
    finally:
        reader.close()
    if not groups:
        raise ValueError(f'bag {bag}: no complete image group on {", ".join(topics)}'
                         + (f' ({len(errors)} unusable messages, first: {errors[0]})' if errors else ''))
    if encoding not in conversions.OUTPUT_ENCODINGS:
        encoding = 'rgb8'  # decoded by the reader; sent as rgb8
    return groups, encoding, compressed


def load_input(options: BenchOptions, rig: Rig) -> BenchInput:
    if options.bag:
        groups, encoding, compressed = bag_groups(options.bag, rig, options.groups)
        what = f'{len(groups)} groups of bag {options.bag} ({"JPEG" if compressed else encoding})'
    else:
        groups = load_or_render_sequence(rig, scene_config(options.scene), options.groups,
                                         PHOTOMETRY[options.photometric])
        encoding, compressed = 'rgb8', False
        what = f'{len(groups)} synthetic {options.scene}-field groups (photometric {options.photometric})'
    first = groups[0].images[0]
    if first is None:  # bag_groups and the synthetic sequences have every camera's image
        raise ValueError('the first group has no image of camera 0')
    size = first.shape
    return BenchInput(f'{what} of {len(rig)} x {size[1]}x{size[0]} RGB, cycled', groups,
                      serialized(groups, encoding, compressed), compressed)


def unpaced_latencies(stitcher: ScheduledStitcher, groups, count: int, node: NodeStages | None = None) -> list[float]:
    """Per-group time from hand-over to finished ERP, worker thread running; with `node`, each
    group's images come from its serialized messages and the node's stages are timed."""
    latencies = []
    for k in range(count):
        images = groups[k % len(groups)].images if node is None else node.images(k)
        output = stitcher.process(Group(time.time_ns(), images))
        latencies.append(output.latency_s)
        if node is not None:
            node.published(output)
    return latencies


class NodeStages:
    """The node's work around a render, timed into the formation's stage records: the input
    conversion of the group's serialized images and the serialization of the ERP for publishing."""

    def __init__(self, bench_input: BenchInput, stage_times) -> None:
        self.input, self.times, self._conversion = bench_input, stage_times, (0.0, 0.0)  # wall, CPU seconds

    def images(self, k: int) -> list[np.ndarray]:
        start, cpu_start = time.perf_counter(), time.process_time()
        images = convert(self.input.raw[k % len(self.input.raw)], self.input.compressed)
        self._conversion = (time.perf_counter() - start, time.process_time() - cpu_start)
        return images

    def published(self, output) -> None:
        start, cpu_start = time.perf_counter(), time.process_time()
        cdr.serialize_image(output.erp, output.group.stamp_ns, 'pano_body')
        self.times.add_to_last('publish', time.perf_counter() - start, time.process_time() - cpu_start)
        self.times.add_to_last('input', *self._conversion)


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
            stitcher.submit(Group(time.time_ns(), groups[k % len(groups)].images))  # restamped to the wall clock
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
    delivered = OutputStatistics(n_input, len(scored), [o.latency_s for o in scored])
    median, p95 = delivered.latency_ms()
    render_median, render_p95 = median_p95([o.processing_s for o in scored], 1e3)
    return {'input_hz': n_input / (window['end'] - window['start']),
            'output_hz': rate_hz([o.completed for o in scored]), 'drop_percent': delivered.drop_percent,
            'late': sum(o.latency_s > stitcher.late_after_s for o in scored), 'median_ms': median, 'p95_ms': p95,
            'render_median_ms': render_median, 'render_p95_ms': render_p95}


def parse_size(text: str) -> ErpGrid:
    try:
        width, height = (int(v) for v in text.lower().split('x'))
    except ValueError:
        raise ValueError(f'ERP size must be WxH (e.g. 1280x640), got {text!r}') from None
    return ErpGrid(width, height)


def bench_pipeline(settings: dict, bank: ProjectionBank, name: str, job_runner: str):
    """The stitcher of `settings` with `name` and `job_runner`, its render budget from the settings."""
    return assemble({**settings, 'method': name, 'job_runner': job_runner}, rig=bank.rig, bank=bank,
                    formation_params=FormationParams(budget=budget_params(settings)))


def formation_report(pipeline) -> tuple[dict, dict, dict]:
    """The stage breakdown (median, P95 ms of wall time), the stages' CPU time (the same) and the
    render budget's counters of a pipeline's formation."""
    times = pipeline.routing.stage_times
    return times.summary(), times.cpu_summary(), pipeline.routing.counters()


@overload
def method_latency(settings: dict, bank: ProjectionBank, name: str, groups, count: int,
                   job_runner: str = 'thread', bench_input: None = None) -> tuple[float, float]: ...


@overload
def method_latency(settings: dict, bank: ProjectionBank, name: str, groups, count: int,
                   job_runner: str, bench_input: BenchInput) -> tuple[tuple[float, float], dict, dict, dict]: ...


def method_latency(settings: dict, bank: ProjectionBank, name: str, groups, count: int,
                   job_runner: str = 'thread', bench_input: BenchInput | None = None):
    """Median / P95 latency ms, and with `bench_input` (the node's conversion and serialization
    timed around each render) also the breakdown, its CPU times and the budget counters."""
    pipeline = bench_pipeline(settings, bank, name, job_runner)
    try:
        stages = None if bench_input is None else NodeStages(bench_input, pipeline.routing.stage_times)
        latency = median_p95(unpaced_latencies(pipeline.scheduler, groups, count, stages), 1e3)
        return latency if bench_input is None else (latency, *formation_report(pipeline))
    finally:
        pipeline.close()


def print_breakdown(summary: dict, counters: dict, cpu: dict, indent: str = '    ') -> None:
    print(f'{indent}stages (median / P95 over the renders; `seams.*` are thread times inside `seams`, narrow/wide_try '
          f'the 72 / 120 px tries at W = 1280; input and publish are the node\'s conversion and ERP serialization, '
          f'outside the render total; CPU: this process\'s CPU time in a top-level stage, the render thread\'s and '
          f'its helpers\' (job processes are not in it), n/a where the stage is timed without it; job.* CPU per '
          f'estimation update):')
    for line in format_breakdown(summary, indent, cpu):
        print(line)
    if counters:
        print(f'{indent}render budget: ' + ', '.join(f'{k} {v}' for k, v in counters.items()))


def render_ms(render, groups, count: int) -> tuple[float, float]:
    """Median / P95 ms of `render(images)` over `count` groups (cycled)."""
    times = []
    for k in range(count):
        start = time.perf_counter()
        render(groups[k % len(groups)].images)
        times.append(time.perf_counter() - start)
    return median_p95(times, 1e3)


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
        composer.close()


def size_scaling(settings: dict, rig, groups, methods, sizes, renders: int,
                 reference: ProjectionBank | None = None, job_runner: str = 'thread') -> dict[str, dict]:
    """Per ERP size 'WxH': bank build time (s) and each method's median latency (ms)."""
    rows = {}
    for text in sizes:
        grid = parse_size(text)
        start = time.perf_counter()
        bank = reference if reference is not None and reference.grid == grid else ProjectionBank(rig, grid)
        built = time.perf_counter() - start
        count = renders if grid.width * grid.height <= 1280 * 640 else max(3, renders // 2)
        sized = {**settings, 'erp_width': grid.width, 'erp_height': grid.height}
        rows[f'{grid.width}x{grid.height}'] = {
            'bank_build_s': built,
            'latency_median_ms': {name: method_latency(sized, bank, name, groups, count, job_runner)[0]
                                  for name in methods}}
        del bank
    return rows


def size_lines(rows: dict[str, dict]) -> list[str]:
    """The scaling table: per size the bank build time and each method's median, relative to the first size."""
    first = next(iter(rows.values()))['latency_median_ms'] if rows else {}
    lines = []
    for size, row in rows.items():
        width, height = size.split('x')
        cells = [f'{name} {median:7.1f} ms (x{median / first[name]:.2f})'
                 for name, median in row['latency_median_ms'].items()]
        lines.append(f'  {int(width):5d}x{int(height):<5d} bank {row["bank_build_s"]:5.1f} s  ' + '  '.join(cells))
    return lines


def stage_figures(summary: dict, cpu: dict) -> dict[str, dict]:
    """Per stage its wall median / P95 and, for a top-level stage, its CPU median (ms; NaN: timed without CPU)."""
    return {name: {'wall_median_ms': median, 'wall_p95_ms': p95,
                   **({'cpu_median_ms': cpu[name][0]} if name in cpu else {})}
            for name, (median, p95) in summary.items()}


def bench(options: BenchOptions) -> dict:
    """Run the bench, print its report, and return its figures: the bank (build time), per method
    the unpaced latency median / P95 and the stages' wall and CPU medians, the feather render,
    the baselines, per ERP size the bank build time and the methods' medians, and the paced runs."""
    settings = resolve({**(read_params_file(options.config) if options.config else {}),
                        **({'calib': options.calib} if options.calib else {}), 'radius_every': options.radius_every},
                       'bench')
    calib, rig = load_rig(settings)
    grid = ErpGrid(settings['erp_width'], settings['erp_height'], np.radians(settings['vertical_span_deg']))
    start = time.perf_counter()
    bank = ProjectionBank(rig, grid)
    built = time.perf_counter() - start
    print(f'rig {calib}; projection bank: {len(rig)} cameras x {len(bank.radii)} radii at {grid.width}x{grid.height} '
          f'built in {built:.2f} s')
    bench_input = load_input(options, rig)
    groups = bench_input.groups
    size = groups[0].images[0].shape
    figures: dict = {'rig': str(calib), 'input': bench_input.description,
                     'bank': {'width': grid.width, 'height': grid.height, 'cameras': len(rig),
                              'radii': len(bank.radii), 'build_s': built},
                     'methods': {}, 'baselines': {}, 'sizes': {}, 'paced': []}
    print(f'input: {bench_input.description}; deadline_ms {settings["deadline_ms"]:g}')
    print(f'\nper-group latency, unpaced, state jobs running ({options.job_runners[0]}, {options.renders} groups, the '
          f'node\'s input conversion and ERP serialization timed around each):')
    baseline = None
    medians: dict[str, float] = {}
    breakdowns = {}
    for name in options.methods:
        (median, p95), summary, cpu, counters = method_latency(settings, bank, name, groups, options.renders,
                                                               options.job_runners[0], bench_input)
        baseline = baseline or median
        medians[name] = median
        breakdowns[name] = summary, counters, cpu
        figures['methods'][name] = {'job_runner': options.job_runners[0], 'renders': options.renders,
                                    'latency_median_ms': median, 'latency_p95_ms': p95,
                                    'stages': stage_figures(summary, cpu), 'render_budget': counters}
        print(f'  {name:14s} median {median:6.1f} ms  p95 {p95:6.1f} ms  x{median / baseline:.2f} vs '
              f'{options.methods[0]}')
    for name, (summary, counters, cpu) in breakdowns.items():
        print(f'\n  {name} breakdown, unpaced:')
        print_breakdown(summary, counters, cpu)
    if options.feather_renders:
        median, p95 = feather_render_ms(bank, groups, options.feather_renders)
        figures['feather'] = {'renders': options.feather_renders, 'median_ms': median, 'p95_ms': p95}
        print(f'\nFixed Feather standalone render ({options.feather_renders} renders, {grid.width}x{grid.height} from '
              f'{len(rig)} x {size[1]}x{size[0]} RGB): median {median:.1f} ms  p95 {p95:.1f} ms (target < 12 ms)')
    if options.baselines:
        ours = medians.get('ours')
        print(f'\nexternal baselines on the same 30 m layers, same run ({options.baseline_renders} renders each):')
        for name in options.baselines:
            stats = baseline_latency(bank, name, groups, options.baseline_renders)
            if isinstance(stats, str):
                figures['baselines'][name] = {'skipped': stats}
                print(f'  {name:22s} {stats}')
                continue
            figures['baselines'][name] = {'median_ms': stats[0], 'p95_ms': stats[1]}
            ratio = f'x{stats[0] / ours:.1f} vs ours' if ours else '(ours not run)'
            print(f'  {name:22s} median {stats[0]:8.1f} ms  p95 {stats[1]:8.1f} ms  {ratio}')
    if options.sizes:
        print(f'\nlatency vs ERP size (unpaced median, {options.size_renders} groups, halved above 1280x640):')
        figures['sizes'] = size_scaling(settings, rig, groups, options.methods, options.sizes, options.size_renders,
                                        bank, options.job_runners[0])
        for line in size_lines(figures['sizes']):
            print(line)
    for name, runner in ((n, r) for n in options.paced for r in options.job_runners):
        pipeline = bench_pipeline(settings, bank, name, runner)
        try:
            stats = paced_run(pipeline.scheduler, groups, options.rate, options.seconds, options.warmup)
            summary, cpu, counters = formation_report(pipeline)
        finally:
            pipeline.close()
        figures['paced'].append({'method': name, 'job_runner': runner, **stats,
                                 'stages': stage_figures(summary, cpu), 'render_budget': counters})
        print(f'\npaced {options.rate:g} Hz for {options.seconds:g} s after {options.warmup:g} s warm-up, {name}, '
              f'jobs in a {runner}: input {stats["input_hz"]:.2f} Hz, '
              f'output {stats["output_hz"]:.2f} Hz, drop {stats["drop_percent"]:.2f} %, late {stats["late"]}, '
              f'latency median {stats["median_ms"]:.1f} ms p95 {stats["p95_ms"]:.1f} ms, '
              f'render median {stats["render_median_ms"]:.1f} ms p95 {stats["render_p95_ms"]:.1f} ms')
        print_breakdown(summary, counters, cpu)
    return figures
