"""Per-stage render times: the stages cover the render (sum within 10 % of its measured time), and
the CPU time of the top-level stages beside their wall time."""
import time

import numpy as np
import pytest

from openpano_ros.core.formation.methods import make_formation
from openpano_ros.core.formation.runtime.stage_times import StageTimes, format_breakdown, is_detail, stage_sum
from openpano_ros.core.pipeline.group import Group
from openpano_ros.sim import FIELD_PHOTOMETRIC, SceneConfig, load_or_render_sequence


def test_stage_times_records_carry_pending_stages_and_summarize():
    times = StageTimes(window=10)
    times.add('accept', 0.004)  # before the render: carried into it
    times.begin()
    times.add('warp', 0.002)
    times.add('seams.cost', 0.001)
    times.add('seams.cost', 0.001)
    total = times.end()
    times.add_to_last('publish', 0.003)
    record = times.records()[0]
    assert record['accept'] == 0.004 and record['seams.cost'] == pytest.approx(0.002)
    assert total >= 0.004 and record['publish'] == 0.003
    assert stage_sum(record) == pytest.approx(0.006)  # accept + warp; details, total and publish excluded
    times.job('radius', 0.2)
    times.job('radius', float('nan'))  # not measured: ignored
    summary = times.summary()
    assert summary['job.radius'] == pytest.approx((200.0, 200.0))
    assert summary['warp'] == pytest.approx((2.0, 2.0))
    assert list(summary).index('accept') < list(summary).index('warp') < list(summary).index('total')
    assert any('seams.cost' in line for line in format_breakdown(summary))


def _burn(cpu_s: float) -> None:
    end = time.process_time() + cpu_s
    while time.process_time() < end:
        pass


def test_stage_cpu_times_beside_the_wall_times(monkeypatch):
    # the CPU clock is this thread's here: the process's other threads (OpenBLAS's worker spins after a
    # threaded call of an earlier test) add their CPU time to the process clock (it failed so in a
    # random-order run)
    monkeypatch.setattr(time, 'process_time', time.thread_time)
    times = StageTimes(window=10)
    with times.stage('accept'):  # before the render: carried into it, CPU too
        _burn(0.01)
    times.begin()
    with times.stage('warp'):
        _burn(0.05)
    with times.stage('gains'):
        time.sleep(0.05)  # wall time, no CPU
    times.add('fusion', 0.002)  # timed by the caller without CPU
    times.add('seams.cost', 0.001, 0.001)  # a detail: wall time only
    times.end()
    times.add_to_last('publish', 0.003, 0.002)
    cpu, wall = times.cpu_records()[0], times.records()[0]
    assert set(cpu) == {'accept', 'warp', 'gains', 'total', 'publish'} and cpu['publish'] == 0.002
    assert cpu['warp'] == pytest.approx(0.05, abs=0.005) and wall['warp'] >= cpu['warp'] - 0.001
    assert cpu['gains'] < 0.005 <= 0.05 <= wall['gains']
    assert cpu['total'] == pytest.approx(cpu['accept'] + cpu['warp'] + cpu['gains'], abs=0.005)
    assert cpu['accept'] == pytest.approx(0.01, abs=0.005)
    summary = times.cpu_summary()
    assert list(summary) == ['accept', 'warp', 'gains', 'fusion', 'total', 'publish']  # no details, no jobs
    assert summary['warp'][0] == pytest.approx(1e3 * cpu['warp']) and np.isnan(summary['fusion'][0])
    times.begin()  # a render without 'gains': counted 0 there
    times.end()
    assert times.cpu_summary()['gains'][0] == pytest.approx(1e3 * cpu['gains'] / 2)
    lines = format_breakdown(times.summary(), '', times.cpu_summary())
    assert lines[0].split() == ['stage', 'wall', 'median', 'ms', 'wall', 'p95', 'ms', 'CPU', 'median', 'ms']
    rows = {line.split()[0]: line.split()[1:] for line in lines[1:]}
    assert rows['fusion'][2] == 'n/a' and len(rows['seams.cost']) == 2  # no CPU column for a detail
    assert float(rows['warp'][2]) == pytest.approx(1e3 * cpu['warp'] / 2, abs=0.01)
    assert len(format_breakdown(times.summary())[1].split()) == 3  # without `cpu`: the wall columns only


@pytest.mark.parametrize('method', ['ours', 'fixed_feather'])
def test_render_stages_sum_to_the_measured_render_time(half_rig, half_bank, method, monkeypatch):
    # the stages' clock is the process's CPU time here: a busy machine preempting the render between two
    # stages adds wall time no stage spent (it failed so under two busy processes), never CPU time
    monkeypatch.setattr(time, 'perf_counter', time.process_time)
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 3, FIELD_PHOTOMETRIC)
    formation = make_formation(method, half_bank)
    first = Group(groups[0].stamp_ns, groups[0].images, index=0)
    for job in formation.jobs(first, ('exposure', 'radius')).values():
        formation.accept(job(), 0)
    formation.render(groups[0].images)  # compiled kernels, buffers
    measured = []
    for k in range(6):
        start = time.perf_counter()
        formation.render(groups[k % 3].images)
        measured.append(time.perf_counter() - start)
    records = formation.stage_times.records()[-6:]
    total = sum(measured)
    assert abs(sum(r['total'] for r in records) - total) <= 0.1 * total
    assert abs(sum(stage_sum(r) for r in records) - total) <= 0.1 * total, records
    expected = {'ours': {'warp', 'seams', 'margin_strips', 'low_band', 'fusion', 'seams.cost', 'seams.terms',
                         'seams.narrow_try', 'seams.wide_try'},
                'fixed_feather': {'warp', 'gains', 'blend'}}[method]
    assert expected <= set(records[-1])
    assert all(v >= 0 for r in records for v in r.values())
    cpu = formation.stage_times.cpu_records()[-6:]
    assert all(r['total'] > 0 for r in cpu)
    if method == 'fixed_feather':  # every stage timed with its CPU: they cover the render's CPU
        cpu_total = sum(r['total'] for r in cpu)
        assert abs(sum(stage_sum(r) for r in cpu) - cpu_total) <= 0.1 * cpu_total + 1e-3, cpu
    summary = formation.stage_times.summary()
    assert 'job.exposure' in summary and summary['job.exposure'][0] > 0  # CPU of the accepted estimate
    if method == 'ours':
        assert summary['job.radius'][0] > summary['job.exposure'][0]
        assert not np.isnan(summary['seams.wide_try'][0]) and not is_detail('seams') and is_detail('seams.cost')
