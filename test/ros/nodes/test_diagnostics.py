"""The stitcher's /diagnostics when something goes wrong: ERROR with its reason when images arrive
but no ERP is published (every image rejected, no complete group, the stitcher process stopped by
SIGSTOP; a render thread that hangs in-process is in test_stitcher's levels test), WARN while the
state jobs are starved, with each kind's age."""
import os
import signal
import subprocess
import sys
import time

import pytest
from support.graph import Graph, diag_values
from support.stitcher_feed import FakeCameras, fed_stitcher, probe_outputs, wait_diag

from openpano_ros.core.pipeline import job_process


def _counts(d: dict, key: str) -> list[int]:
    return [int(v) for v in d[key].split(',')]


@pytest.mark.parametrize('fault', ['every_image_rejected', 'camera_silent'])
def test_no_erp_while_images_arrive_is_an_error_naming_why(small, fault):
    """Good groups first, then the fault: every image of every camera the wrong size, or camera 3
    silent with camera_timeout_s 0 (groups wait for it forever). Images keep arriving, counted per
    camera, no ERP is published, and after error_no_output_s the level is ERROR with the reason."""
    with fed_stitcher(small, rate_hz=10.0, method='fixed_feather', diagnostics_period_s=0.2, error_no_output_s=0.6,
                       camera_timeout_s=0.0, job_runner='thread') as (graph, stitcher, cams, got):
        assert wait_diag(graph, got, lambda d: d['_level'] == 0 and len(got['erp']) >= 3, 30)
        if fault == 'every_image_rejected':
            cams.bad = dict.fromkeys(range(4), 'size')
            reason = 'every image rejected ('
        else:
            cams.skip = {3}
            reason = 'no complete group (no image accepted from cameras 3)'
        assert wait_diag(graph, got, lambda d: d['_level'] == 2 and reason in d['_message'], 30)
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
        assert wait_diag(graph, got, lambda d: d['_level'] < 2 and len(got['erp']) > erps + 3, 30)  # recovers


def test_starved_state_jobs_warn_with_the_age_of_each_kind(small, monkeypatch):
    """The job processes stopped as a busy CPU leaves SCHED_IDLE processes without time: the scheduler
    pauses them for each render (SIGSTOP) and its resume is made a no-op, so no job finishes. The ERP
    keeps coming; after state_stale_s the level is WARN naming the kinds' ages; resumed, it clears."""
    monkeypatch.setattr(job_process.JobProcess, 'resume', lambda self: None)
    with fed_stitcher(small, rate_hz=10.0, method='ours', diagnostics_period_s=0.2, state_stale_s=1.5,
                       job_runner='process', warn_drop_percent=100.0, warn_rate_fraction=0.0,
                       late_after_s=100.0) as (graph, stitcher, cams, got):
        assert wait_diag(graph, got, lambda d: d['_level'] == 1 and 'state jobs starved' in d['_message'], 60)
        d = diag_values(got['diag'][-1])
        assert 'state jobs starved: none finished for ' in d['_message'] and 'radius never' in d['_message']
        assert d['state_age_radius_s'] == d['state_age_exposure_s'] == 'never'
        erps = len(got['erp'])
        assert graph.wait_for(lambda: len(got['erp']) >= erps + 5, 30)  # rendering goes on ...
        # ... still starved (waited for: a busy machine can delay the images past camera_timeout_s, and a
        # message of that moment reads "no input images")
        assert wait_diag(graph, got, lambda d: 'state jobs starved' in d['_message'], 30)
        assert int(diag_values(got['diag'][-1])['jobs_accepted_radius']) == 0
        monkeypatch.undo()  # the next render's resume lets the jobs run
        assert wait_diag(graph, got, lambda d: d['_level'] == 0 and d['state_age_radius_s'] != 'never', 60)
        d = diag_values(got['diag'][-1])
        assert float(d['state_age_radius_s']) < 1.5 and int(d['jobs_accepted_radius']) >= 1


def test_a_sigstop_of_the_stitcher_process_is_an_error_once_it_runs_again(small, tmp_path):
    """The stitcher in its own process (as `ros2 run` starts it), fed at 10 Hz, stopped by SIGSTOP for
    3 s (render thread, executor and all) and continued: while stopped it can say nothing; its first
    judgement after is ERROR naming the stall, and then it renders on."""
    log = (tmp_path / 'stitcher.log').open('w')
    proc = subprocess.Popen([sys.executable, '-m', 'openpano_ros.ros.nodes.stitcher', '--ros-args',
                             '-p', f"calib:={small['calib']}", '-p', 'method:=fixed_feather', '-p', 'erp_width:=320',
                             '-p', 'erp_height:=160', '-p', 'job_runner:=thread', '-p', 'diagnostics_period_s:=0.2'],
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED='1'))
    graph = Graph()
    cams = None
    try:
        _, got = probe_outputs(graph)
        cams = FakeCameras(graph, small, 10.0)
        graph.start()
        assert graph.wait_for(lambda: cams.pubs[0].get_subscription_count(), 60)
        cams.start()
        assert wait_diag(graph, got, lambda d: d['_level'] == 0 and float(d['output_rate_hz']) > 5, 60)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(3.0)  # the stimulus: 3 s stopped (images keep coming)
        before = len(got['diag'])
        os.kill(proc.pid, signal.SIGCONT)
        after = lambda: [diag_values(m) for m in got['diag'][before:]]  # noqa: E731
        assert graph.wait_for(lambda: any(d['_level'] == 2 for d in after()), 30)
        error = next(d for d in after() if d['_level'] == 2)
        assert error['_message'].endswith('while images arrived: the node stalled (its process stopped or starved; '
                                          'no diagnostics either)'), error['_message']
        assert 2.5 <= float(error['_message'].split('no ERP for ')[1].split(' s')[0]) < 10  # the 3 s, measured
        assert wait_diag(graph, got, lambda d: d['_level'] < 2 and float(d['output_rate_hz']) > 5, 30)  # renders on
    finally:
        if cams is not None:
            cams.stop()
        graph.close()
        os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        proc.wait(timeout=30)
        log.close()
