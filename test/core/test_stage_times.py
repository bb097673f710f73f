"""Per-stage render times: the stages cover the render (sum within 10 % of its measured time)."""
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


@pytest.mark.parametrize('method', ['ours', 'fixed_feather'])
def test_render_stages_sum_to_the_measured_render_time(rig, bank, method):
    groups = load_or_render_sequence(rig, SceneConfig(kind='near'), 3, FIELD_PHOTOMETRIC)
    formation = make_formation(method, bank)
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
    # over the six renders (a busy machine may preempt one between two stages)
    total = sum(measured)
    assert abs(sum(r['total'] for r in records) - total) <= 0.1 * total
    assert abs(sum(stage_sum(r) for r in records) - total) <= 0.1 * total, records
    expected = {'ours': {'warp', 'seams', 'margin_strips', 'low_band', 'fusion', 'seams.cost', 'seams.gains',
                         'seams.narrow_try', 'seams.wide_try'},
                'fixed_feather': {'warp', 'gains', 'blend'}}[method]
    assert expected <= set(records[-1])
    assert all(v >= 0 for r in records for v in r.values())
    summary = formation.stage_times.summary()
    assert 'job.exposure' in summary and summary['job.exposure'][0] > 0  # CPU of the accepted estimate
    if method == 'ours':
        assert summary['job.radius'][0] > summary['job.exposure'][0]
        assert not np.isnan(summary['seams.wide_try'][0]) and not is_detail('seams') and is_detail('seams.cost')
