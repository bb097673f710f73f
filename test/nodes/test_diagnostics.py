"""The stitcher's /diagnostics when something goes wrong: ERROR with its reason when images arrive
but no ERP is published (every image rejected, no complete group; the stalled render is in
test_stitcher's levels test), WARN while the state jobs are starved, with each kind's age."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from graph_helpers import diag_values, small_setup  # noqa: E402
from test_stitcher import _fed_stitcher, _wait_diag  # noqa: E402

from openpano_ros.core.pipeline import job_process  # noqa: E402


@pytest.fixture(scope='module')
def small(tmp_path_factory):
    return small_setup(tmp_path_factory)


def _counts(d: dict, key: str) -> list[int]:
    return [int(v) for v in d[key].split(',')]


@pytest.mark.parametrize('fault', ['every_image_rejected', 'camera_silent'])
def test_no_erp_while_images_arrive_is_an_error_naming_why(small, fault):
    """Good groups first, then the fault: every image of every camera the wrong size, or camera 3
    silent with camera_timeout_s 0 (groups wait for it forever). Images keep arriving, counted per
    camera, no ERP is published, and after error_no_output_s the level is ERROR with the reason."""
    with _fed_stitcher(small, rate_hz=10.0, method='fixed_feather', diagnostics_period_s=0.2, error_no_output_s=0.6,
                       camera_timeout_s=0.0, job_runner='thread') as (graph, stitcher, cams, got):
        assert _wait_diag(graph, got, lambda d: d['_level'] == 0 and len(got['erp']) >= 3, 30)
        if fault == 'every_image_rejected':
            cams.bad = {i: 'size' for i in range(4)}
            reason = 'every image rejected ('
        else:
            cams.skip = {3}
            reason = 'no complete group (no image accepted from cameras 3)'
        assert _wait_diag(graph, got, lambda d: d['_level'] == 2 and reason in d['_message'], 30)
        d = diag_values(got['diag'][-1])
        assert d['_message'].startswith('no ERP for ') and f' s while images arrive: {reason}' in d['_message']
        erps = len(got['erp'])
        arrived, rejected = _counts(d, 'arrived_images'), _counts(d, 'rejected_images')
        assert graph.wait_for(lambda: _counts(diag_values(got['diag'][-1]), 'arrived_images')[0] >= arrived[0] + 5,
                              30)  # images keep arriving and are counted ...
        assert len(got['erp']) == erps  # ... and still no ERP
        if fault == 'every_image_rejected':
            assert all(r >= 5 for r in rejected) and all(a > r for a, r in zip(arrived, rejected))
        else:
            assert arrived[3] < arrived[0] - 5 and rejected == [0, 0, 0, 0]
        cams.bad, cams.skip = {}, set()
        assert _wait_diag(graph, got, lambda d: d['_level'] < 2 and len(got['erp']) > erps + 3, 30)  # recovers


def test_starved_state_jobs_warn_with_the_age_of_each_kind(small, monkeypatch):
    """The job processes stopped as a busy CPU leaves SCHED_IDLE processes without time: the scheduler
    pauses them for each render (SIGSTOP) and its resume is made a no-op, so no job finishes. The ERP
    keeps coming; after state_stale_s the level is WARN naming the kinds' ages; resumed, it clears."""
    monkeypatch.setattr(job_process.JobProcess, 'resume', lambda self: None)
    with _fed_stitcher(small, rate_hz=10.0, method='ours', diagnostics_period_s=0.2, state_stale_s=1.5,
                       job_runner='process', warn_drop_percent=100.0, warn_rate_fraction=0.0,
                       late_after_s=100.0) as (graph, stitcher, cams, got):
        assert _wait_diag(graph, got, lambda d: d['_level'] == 1 and 'state jobs starved' in d['_message'], 60)
        d = diag_values(got['diag'][-1])
        assert 'state jobs starved: none finished for ' in d['_message'] and 'radius never' in d['_message']
        assert d['state_age_radius_s'] == d['state_age_exposure_s'] == 'never'
        erps = len(got['erp'])
        assert graph.wait_for(lambda: len(got['erp']) >= erps + 5, 30)  # rendering goes on ...
        d = diag_values(got['diag'][-1])
        assert int(d['jobs_accepted_radius']) == 0 and 'state jobs starved' in d['_message']  # ... starved
        monkeypatch.undo()  # the next render's resume lets the jobs run
        assert _wait_diag(graph, got, lambda d: d['_level'] == 0 and d['state_age_radius_s'] != 'never', 60)
        d = diag_values(got['diag'][-1])
        assert float(d['state_age_radius_s']) < 1.5 and int(d['jobs_accepted_radius']) >= 1
