"""Pipeline.warm_render (the node's start-up): after it the first real group loads no compiled
kernel, so it renders as fast as the next ones; its own formation leaves the pipeline's state alone."""
import json
import subprocess
import sys

import pytest

PROBE = """
import json, sys
import numpy as np
from numba.core.registry import CPUDispatcher
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.assembly import assemble
from openpano_ros.paths import default_calib

def loaded():
    return {f'{name}.{attr}': len(value.signatures) for name, module in list(sys.modules.items())
            if name.startswith('openpano_ros.') and module is not None
            for attr, value in vars(module).items() if isinstance(value, CPUDispatcher)}

method, warm = sys.argv[1], sys.argv[2] == 'warm'
rig = load_camchain(default_calib()).scaled(0.25)
pipeline = assemble({'method': method, 'erp_width': 320, 'erp_height': 160, 'job_runner': 'thread'}, rig=rig)
if warm:
    pipeline.warm_render()
before = loaded()
rng = np.random.default_rng(0)
images = [rng.integers(0, 256, (cam.height, cam.width, 3), np.uint8) for cam in rig.cameras]
pipeline.routing.render(images)
after = loaded()
pipeline.close()
print(json.dumps(sorted(k for k in after if after[k] > before.get(k, 0))))
"""


def kernels_loaded_by_the_first_group(method: str, warm: bool) -> list[str]:
    """In a fresh process (nothing compiled yet): the numba kernels the first render of a textured
    group loads or compiles."""
    run = subprocess.run([sys.executable, '-c', PROBE, method, 'warm' if warm else 'cold'], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize('method', ['ours', 'depth'])
def test_after_the_warm_render_the_first_group_loads_no_kernel(method):
    assert kernels_loaded_by_the_first_group(method, warm=False)  # what the warm render is for
    assert kernels_loaded_by_the_first_group(method, warm=True) == []


def test_the_warm_render_leaves_the_pipelines_state_alone(half_rig, half_bank):
    from openpano_ros.core.pipeline.assembly import assemble
    pipeline = assemble({'method': 'ours', 'erp_width': half_bank.grid.width, 'erp_height': half_bank.grid.height,
                         'job_runner': 'thread'}, rig=half_rig, bank=half_bank)
    try:
        before = pipeline.routing.state()
        assert pipeline.warm_render() > 0
        after = pipeline.routing.state()
        assert json.dumps(before, default=str, sort_keys=True) == json.dumps(after, default=str, sort_keys=True)
        assert pipeline.routing.stage_times.summary() == {} and pipeline.routing.last_render is None
    finally:
        pipeline.close()
