"""`openpano evaluate` end to end on a short synthetic near-field sequence: tables, figures,
Ours best or tied on geometry with its gain over Fixed Radius, external baselines side by side."""
import re
import shutil

import cv2
import pytest

from openpano_ros.cli.main import main


def header(table: str) -> list[str]:
    """Column names after the first (the method)."""
    line = next(line for line in table.splitlines() if line.startswith('| Method'))
    return [c.strip() for c in line.strip('|').split('|')][1:]


def rows(table: str) -> dict[str, list[str]]:
    out = {}
    for line in table.splitlines():
        if line.startswith('| ') and not line.startswith('| Method') and not line.startswith('| Condition'):
            cells = [c.strip().strip('*') for c in line.strip('|').split('|')]
            out[cells[0]] = cells[1:]
    return out


@pytest.fixture(scope='module')
def evaluated(tmp_path_factory):
    out = tmp_path_factory.mktemp('eval')
    code = main(['evaluate', '--synthetic', 'near', '--groups', '4', '--out', str(out),
                 '--methods', 'fixed_feather', 'fixed_radius', 'ours',
                 '--baselines', 'cv_feather', 'cv_dp_multiband', 'enblend'])
    assert code == 0
    return out


def test_quality_table_shows_ours_best_and_its_gain_over_fixed_radius(evaluated):
    table = (evaluated / 'quality_near.md').read_text()
    r = rows(table)
    reference = r.pop('True depth (reference)')  # each layer projected at the scene's true depth
    assert set(r) == {'Fixed Feather', 'Fixed Radius', 'Ours'}
    index = header(table).index
    true_p90 = index('True P90')
    for col in (index('AKAZE Med.'), index('AKAZE P90'), index('True Med.'), true_p90):
        values = {name: float(cells[col]) for name, cells in r.items()}
        assert values['Ours'] <= min(values.values()) + 1e-9, (col, values)
    assert float(reference[true_p90]) < float(r['Ours'][true_p90]) / 5  # what the true geometry reaches
    # the 30 m layers are the same for Fixed Feather and Fixed Radius: identical geometry
    assert r['Fixed Feather'][:2] == r['Fixed Radius'][:2]
    gain = r['Ours'][index('True vs fixed_radius')]  # e.g. "-52.1 % / -59.3 %"
    med, p90 = (float(x) for x in re.findall(r'([+-]\d+\.\d) %', gain))
    assert med < -30 and p90 < -30
    depth = index('Depth err. (1/m)')
    assert float(r['Ours'][depth]) < float(r['Fixed Radius'][depth])  # radius closer to the true depth


def test_style_and_temporal_tables(evaluated):
    style = rows((evaluated / 'style_near.md').read_text())
    for name, cells in style.items():
        med, p90, worst, rgb, ciede = (float(c) for c in cells)
        assert med <= p90 <= worst and ciede > 0
    assert float(style['Fixed Radius'][4]) < float(style['Fixed Feather'][4])  # seams cut the colour step
    temporal = (evaluated / 'temporal_near.md').read_text()
    (cells,) = rows(temporal).values()
    two, imm, ours = (int(c) for c in cells[:3])
    assert two <= imm and ours <= imm
    accelerated, confirmed = (int(c) for c in cells[4].split('/'))
    assert accelerated + confirmed <= ours


def test_baseline_table_reports_latency_ratios_measured_side_by_side(evaluated):
    text = (evaluated / 'baselines_near.md').read_text()
    r = rows(text)
    assert r['Ours (this pipeline)'][-1] == 'x1.00'
    for label in ('Feather only (OpenCV)', 'DP seam + multi-band (OpenCV)'):
        assert r[label][0] == '0' and re.fullmatch(r'x\d+\.\d\d', r[label][-1]), r[label]
        assert float(r[label][4]) > 0
    enblend = r['enblend seam + multi-resolution blend']
    if shutil.which('enblend'):
        assert enblend[0] == '0' and enblend[-1].startswith('x')
    else:
        assert enblend[0] == '--' and 'skipped: enblend is not installed' in text


def test_figures_are_written(evaluated):
    names = {p.name for p in evaluated.glob('*.png')}
    assert 'fig_bars_near.png' in names
    assert any(n.startswith('fig_overlap_near_f') for n in names)
    assert 'fig_seams_near_ours_f3.png' in names and 'erp_near_ours.png' in names
    overlay = cv2.imread(str(next(evaluated.glob('fig_overlap_near_f*.png'))))
    assert overlay is not None and overlay.shape[0] > 300  # one row per method


def test_bag_input_needs_a_camchain(capsys):
    assert main(['evaluate', '--bag', '/nonexistent']) == 2
    assert '--calib' in capsys.readouterr().err


def test_bag_input_scores_every_method(tmp_path):
    from replay_bags import camera_records, scaled_camchain, stamps, synthetic_images, write_records

    topics = [f'/rig/cam{i}/image_raw' for i in range(4)]
    calib = scaled_camchain(tmp_path / 'rig.yaml', topics)
    bag = write_records(tmp_path / 'flight', camera_records(topics, stamps(4), synthetic_images(3)))
    out = tmp_path / 'eval'
    assert main(['evaluate', '--bag', str(bag), '--calib', str(calib), '--groups', '4', '--out', str(out),
                 '--methods', 'fixed_radius', 'ours', '--no-ablation']) == 0
    tables = list(out.glob('quality_*.md'))
    assert len(tables) == 1
    table = rows(tables[0].read_text())
    assert set(table) == {'Fixed Radius', 'Ours'}
    # geometry (AKAZE median, P90) is measured from the bag's own images: Ours is no worse
    assert float(table['Ours'][0]) <= float(table['Fixed Radius'][0]) + 1e-6
