"""The stitcher settings table: checking, params files, and one assembly for every entry point."""

import pytest
from support.paths import CONFIG, README

from openpano_ros.core.pipeline.assembly import assemble
from openpano_ros.core.pipeline.scheduler import job_niceness
from openpano_ros.core.pipeline.settings import OFFLINE_SCHEDULE, SETTINGS, defaults, read_params_file, resolve

STITCHER_YAML = CONFIG / 'stitcher.yaml'


def test_unknown_key_in_params_file_names_key_and_file(tmp_path):
    path = tmp_path / 'p.yaml'
    path.write_text('stitcher:\n  ros__parameters:\n    method: ours\n    render_thread: 3\n')
    with pytest.raises(ValueError, match=r"p\.yaml: unknown stitcher parameter 'render_thread'"):
        read_params_file(path)


@pytest.mark.parametrize('key, value, message', [
    ('queue_size', 0, r'queue_size: must be within \[1, 100\]'),
    ('method', 'nope', 'method: must be one of fixed_feather'),
    ('job_runner', 'gpu', 'job_runner: must be one of thread, process'),
    ('render_threads', True, 'render_threads: expected an integer'),
    ('late_after_s', float('nan'), 'late_after_s: must be finite'),
    ('sector_size', [640], 'sector_size: expected 2 values'),
    ('erp_width', 12.5, 'erp_width: expected an integer'),
    ('rig_mounting', [0.0, 90.0], r'rig_mounting: expected \[roll, pitch, yaw\]'),
])
def test_bad_values_are_refused_with_the_key(key, value, message):
    with pytest.raises(ValueError, match=message):
        resolve({key: value}, 'test')


def test_integers_are_accepted_for_floats_and_every_default_passes_its_own_check():
    assert resolve({'late_after_s': 1})['late_after_s'] == 1.0
    for name, value in defaults().items():
        assert SETTINGS[name].check(value, 'defaults') == value


def test_params_file_and_assembly_give_the_node_settings(tmp_path):
    """What replay / bench / evaluate build from config/stitcher.yaml is what the node builds."""
    path = tmp_path / 'p.yaml'
    path.write_text(STITCHER_YAML.read_text().replace('job_runner: "process"', 'job_runner: "thread"')
                    .replace('render_threads: 2', 'render_threads: 3').replace('erp_width: 1280', 'erp_width: 320')
                    .replace('erp_height: 640', 'erp_height: 160').replace('radius_every: 5', 'radius_every: 7'))
    pipeline = assemble(read_params_file(path))
    try:
        scheduler = pipeline.scheduler
        assert scheduler.job_runner == 'thread' and all(lane.process is None for lane in scheduler._lanes.values())
        assert pipeline.formation_params.render_threads == 3
        assert (scheduler.radius_every, scheduler.exposure_every, scheduler.late_after_s) == (7, 10, 0.1)
        assert (pipeline.grid.width, pipeline.grid.height) == (320, 160)
    finally:
        pipeline.close()


def test_future_window_must_exceed_the_sync_tolerance():
    with pytest.raises(ValueError, match='max_future_s .* must exceed sync_tolerance_s'):
        resolve({'max_future_s': 0.004, 'sync_tolerance_s': 0.005}, 'test')
    assert resolve({'max_future_s': 0.0, 'sync_tolerance_s': 0.005})['max_future_s'] == 0.0


def test_readme_lists_every_stitcher_setting_with_its_default():
    readme = README.read_text()
    for name, setting in SETTINGS.items():
        row = next((line for line in readme.splitlines() if line.startswith(f'| `{name}` |')), None)
        assert row is not None, f'README parameters table lacks {name}'
        default = row.split('|')[2].strip()
        assert default == ('""' if setting.default == '' else '[]' if setting.default == []
                           else str(setting.default).lower() if isinstance(setting.default, bool)
                           else str(setting.default)), (name, default)


def test_a_nice_level_may_come_as_an_integer_and_only_as_one_of_the_levels():
    priority = SETTINGS['job_priority']
    assert priority.numeric_choices and priority.check(10, 'p') == '10' and priority.check('idle', 'p') == 'idle'
    for bad in (25, True, 1.5):
        with pytest.raises(ValueError, match='job_priority'):
            priority.check(bad, 'p')
    assert not SETTINGS['method'].numeric_choices and not SETTINGS['erp_width'].numeric_choices


def test_the_offline_schedule_is_valid_and_runs_the_jobs_at_normal_priority():
    """Evaluation and replay --fast wait for every job: at 'idle' they would crawl wherever other software
    takes the CPU (nice 19 threads, SCHED_IDLE processes)."""
    resolved = resolve(OFFLINE_SCHEDULE)
    assert {key: resolved[key] for key in OFFLINE_SCHEDULE} == OFFLINE_SCHEDULE
    assert job_niceness(OFFLINE_SCHEDULE['job_priority']) == (0, False)
