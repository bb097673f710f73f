"""What a stitcher configuration will need in memory, computed before anything is allocated.

Three parts, from the ERP size, the cameras and the method:
* bank: the projection bank's layers (core.geometry.projection_bank): per camera and radius one
  int16 x 2 + uint16 map, a bool mask and a float32 weight per ERP pixel (11 B); a camera at the
  body origin shares one layer across the radii. Exact.
* tables: what the method builds and renders with beyond the bank (warp plans, seam and blend
  tables, the layers' build temporaries, render buffers) per ERP pixel, plus a fixed part (state
  jobs' working set, pools). Calibrated, see CALIBRATION.
* buffers: the camera groups in flight (the queue, the one being rendered and the one being
  assembled), 3 bytes per camera pixel. Exact.
With `job_runner='process'` each job process adds its interpreter and imports (JOB_PROCESS_BYTES).

CALIBRATION: per method, the peak RSS growth (VmHWM) of a fresh process from after its imports
through `assemble()` and 8 renders of the built-in rig (job_runner 'thread', so the state jobs'
memory is in it) was measured at ERP 640x320 and 1280x640; with the bank subtracted, the two
sizes give the two unknowns (bytes per ERP pixel, fixed bytes) of each method. Measured on
2026-12-23 (numpy 2, OpenCV 4.12, x86-64); test/robustness/test_memory_model.py measures the same
growth again and checks the estimate within a factor.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from openpano_ros.core.geometry.rig import Rig

LAYER_BYTES_PER_PIXEL = 2 * 2 + 2 + 1 + 4  # map1 (int16 x 2), map2 (uint16), valid, weight (float32)
BANK_RADII = 5  # core.geometry.projection_bank.RADIUS_BANK_M
# method: (bytes per ERP pixel beyond the bank, fixed bytes), see CALIBRATION
CALIBRATION: dict[str, tuple[float, float]] = {
    'fixed_feather': (171.0, 5e6),
    'fixed_radius': (88.0, 65e6),
    'global_radius': (116.0, 93e6),
    'per_seam': (76.0, 113e6),
    'ours': (79.0, 109e6),
    'depth': (123.0, 308e6),
}
# a method added without a calibration: the largest of both parts (an upper bound)
UNCALIBRATED = (max(p for p, _ in CALIBRATION.values()), max(f for _, f in CALIBRATION.values()))
DEPTH_FLOW_WIDTH = 640  # the depth job's fixed part was measured at this depth_flow_width
JOB_PROCESS_BYTES = 70e6  # one job process's interpreter and imports (issue 33: 70 MB at start)
GROUPS_IN_FLIGHT = 2  # beyond the queue: the group rendered and the group being assembled
DEFAULT_SHARE = 0.8  # default limit: this share of the memory available at start-up
MIB = 2 ** 20


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a configuration needs, by part."""

    bank: int
    tables: int
    buffers: int
    job_processes: int

    @property
    def total(self) -> int:
        return self.bank + self.tables + self.buffers + self.job_processes

    def describe(self) -> str:
        return (f'{self.total / MIB:.0f} MiB (bank {self.bank / MIB:.0f}, tables {self.tables / MIB:.0f}, '
                f'buffers {self.buffers / MIB:.0f}, job processes {self.job_processes / MIB:.0f})')


def bank_layers(rig: Rig) -> int:
    """Distinct layers of the projection bank: one per radius, one for a camera at the body origin."""
    return sum(1 if np.linalg.norm(cam.center_body) < 1e-9 else BANK_RADII for cam in rig.cameras)


def estimate(rig: Rig, erp_width: int, erp_height: int, method: str, queue_size: int = 2,
             depth_flow_width: int = DEPTH_FLOW_WIDTH, job_runner: str = 'process') -> MemoryEstimate:
    """The memory of the stitcher of these settings (module docstring); nothing is allocated."""
    pixels = erp_width * erp_height
    per_pixel, fixed = CALIBRATION.get(method, UNCALIBRATED)
    if method == 'depth':  # its state job works on a grid depth_flow_width wide
        fixed *= (depth_flow_width / DEPTH_FLOW_WIDTH) ** 2
    group = sum(cam.width * cam.height * 3 for cam in rig.cameras)
    lanes = 1 if method in CALIBRATION and method != 'depth' else 2  # depth jobs have a lane of their own
    processes = lanes if job_runner == 'process' else 0
    return MemoryEstimate(bank=bank_layers(rig) * pixels * LAYER_BYTES_PER_PIXEL,
                          tables=round(per_pixel * pixels + fixed), buffers=(queue_size + GROUPS_IN_FLIGHT) * group,
                          job_processes=round(processes * JOB_PROCESS_BYTES))


def estimate_for(settings: dict, rig: Rig) -> MemoryEstimate:
    """`estimate` of resolved stitcher settings (core.pipeline.settings)."""
    return estimate(rig, settings['erp_width'], settings['erp_height'], settings['method'], settings['queue_size'],
                    settings['depth_flow_width'], settings['job_runner'])


def available_bytes() -> int:
    """MemAvailable of /proc/meminfo, else the physical memory (os.sysconf)."""
    try:
        with open('/proc/meminfo') as meminfo:
            for line in meminfo:
                if line.startswith('MemAvailable:'):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES')


def limit_bytes(limit_mb: int) -> tuple[int, str]:
    """The limit of a `memory_limit_mb` setting and how it was chosen (0: DEFAULT_SHARE of available)."""
    if limit_mb > 0:
        return round(limit_mb * MIB), f'memory_limit_mb {limit_mb:g}'
    available = available_bytes()
    return round(DEFAULT_SHARE * available), f'{DEFAULT_SHARE:.0%} of the {available / MIB:.0f} MiB available'


def check_memory(settings: dict, rig: Rig) -> str:
    """One line: what the stitcher of `settings` needs against the limit (`memory_limit_mb`);
    ValueError with the figures when it needs more."""
    need = estimate_for(settings, rig)
    limit, source = limit_bytes(settings['memory_limit_mb'])
    line = (f"ERP {settings['erp_width']}x{settings['erp_height']}, {len(rig)} cameras, method {settings['method']}: "
            f'needs about {need.describe()}; limit {limit / MIB:.0f} MiB ({source})')
    if need.total > limit:
        raise ValueError(f'{line}: refused (a smaller ERP, or a larger memory_limit_mb)')
    return line
