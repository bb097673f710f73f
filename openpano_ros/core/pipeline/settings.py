"""The stitcher's settings: one table of name, default (the paper's value), description, whether it
may change at runtime, and constraints. The node declares its parameters from it,
`config/stitcher.yaml` is checked against it (test), and replay, bench and evaluate resolve their
settings through `resolve` / `read_params_file`, so every entry point runs the same stitcher.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from openpano_ros.core.formation.estimate.depth.numerics import FLOW_PRESETS
from openpano_ros.core.formation.methods import METHODS
from openpano_ros.core.geometry.camchain_yaml import load_yaml_file
from openpano_ros.core.navigation.rig_poses import mounting_from_setting
from openpano_ros.core.pipeline.scheduler import JOB_PRIORITIES, JOB_RUNNERS

DEFAULT_METHOD = 'depth'
INPUT_MODES = ('separate', 'fourup')
FOURUP_LAYOUTS = ('1x4', '2x2')
RELIABILITIES = ('best_effort', 'reliable')
BODY_FRAMES = ('auto', 'imu', 'cam0')
LAYER_BUILDS = ('background', 'render')
VIGNETTING = ('off', 'correct')


@dataclass(frozen=True)
class Setting:
    """One stitcher setting. `choices` names the allowed strings (`method` takes the names of the
    methods table, which grows); `low`/`high` bound numbers (and list elements); `length` fixes a
    list's length; `element` is the type of a list's elements; `cli` is the command-line flag of a
    setting the CLIs share (the navigation options)."""

    name: str
    default: Any
    description: str
    runtime: bool = False
    choices: tuple[str, ...] | None = None
    low: float | None = None
    high: float | None = None
    length: int | None = None
    element: type | None = None
    cli: str | None = None

    @property
    def kind(self) -> type:
        return type(self.default)

    def allowed(self) -> tuple[str, ...] | None:
        return tuple(METHODS) if self.name == 'method' else self.choices

    @property
    def numeric_choices(self) -> bool:
        """A string setting some of whose choices are integers (job_priority '0'..'19'), which takes an
        integer for them too."""
        return self.kind is str and any(choice.isdigit() for choice in self.allowed() or ())

    def check(self, value: Any, source: str) -> Any:
        """`value` converted to this setting's type; ValueError naming `source` and the key."""
        where = f'{source}: {self.name}'
        if self.kind is list:
            if not isinstance(value, (list, tuple)):
                raise ValueError(f'{where}: expected a list, got {value!r}')
            if self.length is not None and len(value) != self.length:
                raise ValueError(f'{where}: expected {self.length} values, got {len(value)}')
            element = self.element or (type(self.default[0]) if self.default else str)
            return [self._scalar(v, element, where) for v in value]
        return self._scalar(value, self.kind, where)

    def _scalar(self, value: Any, kind: type, where: str) -> Any:
        if kind is bool:
            if not isinstance(value, bool):
                raise ValueError(f'{where}: expected true or false, got {value!r}')
            return value
        if kind in (int, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                    kind is int and isinstance(value, float) and not value.is_integer()):
                raise ValueError(f'{where}: expected {"an integer" if kind is int else "a number"}, got {value!r}')
            value = kind(value)
            if value != value or value in (float('inf'), float('-inf')):
                raise ValueError(f'{where}: must be finite, got {value!r}')
            if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
                raise ValueError(f'{where}: must be within [{self.low}, {self.high}], got {value!r}')
            return value
        allowed = self.allowed()
        if self.numeric_choices and isinstance(value, int) and not isinstance(value, bool):
            value = str(value)  # `-p job_priority:=10` (a ROS override types digits as an integer)
        if not isinstance(value, str):
            raise ValueError(f'{where}: expected a string, got {value!r}')
        if allowed is not None and value not in allowed:
            raise ValueError(f'{where}: must be one of {", ".join(allowed)}, got {value!r}')
        return value


S = Setting
STITCHER_SETTINGS: tuple[Setting, ...] = (
    S('managed', False, 'a lifecycle node: configure, activate, deactivate and cleanup by lifecycle_msgs '
      'transitions (false: configured and active at start)'),
    S('calib', '', 'Kalibr camchain YAML; empty = the installed default rig (calib/openpano_rig.yaml)'),
    S('method', DEFAULT_METHOD, 'formation method (the name -> factory table core.formation.methods)', runtime=True),
    S('erp_width', 1280, 'ERP width (px)', low=16, high=16384),
    S('erp_height', 640, 'ERP height (px)', low=8, high=8192),
    S('vertical_span_deg', 180.0, 'vertical field of view of the ERP (deg)', low=10.0, high=180.0),
    S('body_frame', 'auto', "ERP body frame: 'auto', 'imu' or 'cam0' (see core.geometry.rig)", choices=BODY_FRAMES),
    S('body_rpy_deg', [0.0, 0.0, 0.0], 'roll, pitch, yaw (deg) applied to the ERP body frame', length=3,
      element=float, low=-360.0, high=360.0),
    S('input_mode', 'separate', "'separate' (one topic per camera) or 'fourup' (one concatenated image)",
      choices=INPUT_MODES),
    S('image_topics', [], 'camera image topics in camera order; empty = the camchain rostopic entries '
      '(else pano/cam{i}/image_raw)', element=str),
    S('fourup_topic', 'pano/fourup/image_raw', "the 4-up image topic ('fourup' input)"),
    S('fourup_layout', '1x4', "'1x4' ([cam0|cam1|cam2|cam3]) or '2x2' ([[cam0, cam1], [cam2, cam3]])",
      choices=FOURUP_LAYOUTS),
    S('compressed_input', False, 'subscribe sensor_msgs/CompressedImage on <topic>/compressed'),
    S('input_reliability', 'best_effort', "image subscriptions: 'best_effort' (sensor-data QoS) or 'reliable'",
      choices=RELIABILITIES),
    S('input_depth', 2, 'image subscription history depth per camera (deeper than queue_size only adds stale '
      'frames to the burst after a stall)', low=1, high=1000),
    S('sync_tolerance_s', 0.0, 'stamp tolerance of the synchronizer (s); 0 = exact stamps', low=0.0, high=1.0),
    S('sync_buffer', 10, 'pending stamps kept by the synchronizer', low=1, high=1000),
    S('max_future_s', 1.0, 'stamps further than this from the newest complete group (ahead or behind) are '
      'rejected unless most cameras agree on the jump (s); 0 = off; more than sync_tolerance_s', low=0.0, high=1e6),
    S('camera_timeout_s', 0.5, 'a camera silent this long is absent: render from the others (0 = wait forever)',
      low=0.0, high=3600.0),
    S('erp_topic', 'pano/erp', 'ERP output topic (relative: in the node namespace)'),
    S('erp_frame_id', 'pano_body', 'frame_id of the ERP (the body frame B)'),
    S('erp_depth', 2, 'ERP publisher history depth (reliable)', low=1, high=1000),
    S('publish_compressed', False, 'also publish JPEG <erp_topic>/compressed', runtime=True),
    S('jpeg_quality', 80, 'JPEG quality of <erp_topic>/compressed', runtime=True, low=1, high=100),
    S('sectors', 0, 'number of perspective sectors pano/sector{k}/image_raw (0 = off)', low=0, high=64),
    S('sector_fov_deg', 90.0, 'horizontal field of view of a sector (deg)', low=1.0, high=179.0),
    S('sector_size', [640, 480], 'sector width, height (px)', length=2, element=int, low=16, high=16384),
    S('sector_frame_prefix', 'pano_sector', 'sector frame ids are <prefix>{k}'),
    S('coverage_topic', '', 'coverage mask topic (published once, transient-local); empty = <erp_topic>/coverage'),
    S('pose_topic', 'pano/nav/pose', "the rig's navigation pose (geometry_msgs/PoseStamped of the FLU body, "
      "nav_bridge's); method 'depth' carries its band depth with it between estimates ('' = off)"),
    S('rig_mounting', [0.0, 0.0, 0.0], "the ERP body frame on the pose topic's FLU body: roll, pitch, yaw (deg, "
      'about FLU x, y, z) from looking forward along x, then optionally x, y, z (m) of its origin', element=float,
      low=-360.0, high=360.0),
    S('queue_size', 2, 'input queue of groups (drop-oldest)', low=1, high=100),
    S('radius_every', 5, 'radius/seam state job every N processed groups', low=1, high=100000),
    S('exposure_every', 10, 'exposure job every N processed groups', low=1, high=100000),
    S('depth_every', 5, "method 'depth': each overlap's band depth estimated at least N groups apart (a depth job "
      'takes the overlaps that are due)', low=1, high=100000),
    S('depth_measure_every', 4, "method 'depth': an overlap's estimate measures afresh (DIS flow, triangulation, "
      'the calibration check) at least every N-th time; in between, where the pose is known and the rig moved at '
      "most 0.1 m since the accepted map's estimate, it refines that map carried to the group's pose, at about half "
      'the CPU (1 = always measure)', low=1, high=1000),
    S('depth_flow_width', 640, "method 'depth': ERP width of the grid the band correspondence and depth maps are "
      'computed on (cost grows with its square)', low=64, high=16384),
    S('depth_flow_preset', 'fine', "method 'depth': DIS optical flow preset (OpenCV's; 'fine': medium refined "
      "to full resolution; 'fine_fast': fine without variational refinement, patches every 4 px)",
      choices=tuple(FLOW_PRESETS)),
    S('depth_refine_steps', 4, "method 'depth': photometric refinement of each estimate, hypotheses on each side "
      'within +-10 % inverse depth (0 = none)', low=0, high=64),
    S('depth_smoothing', 0.5, "method 'depth': weight of a new depth estimate in the temporal blend (1 = no "
      'smoothing; a scene change, and any pixel where the new estimate fits the images clearly better, is '
      'taken at once)', low=0.01, high=1.0),
    S('job_runner', 'process', "where state jobs compute: 'process' (SCHED_IDLE helper processes the worker "
      "threads wait on, one for exposure and radius jobs, one for depth jobs; keeps rendering on time on "
      "small CPUs) or 'thread' (the worker threads themselves)",
      choices=JOB_RUNNERS),
    S('job_priority', 'idle', "how the state jobs share the CPU: 'idle' (nice 19 and SCHED_IDLE: only CPU time "
      "nothing else wants, so they stop while other software keeps the CPU busy) or a nice level 0..19 at normal "
      "scheduling (a share of a busy CPU, taken beside the render while the stitcher is behind)",
      choices=JOB_PRIORITIES),
    S('job_cpu_cores', 0.25, 'CPU the state jobs may use on average (cores; each job is charged its measured CPU '
      'time, new jobs wait while they are over it: room for the drone\'s other software); 0 = no limit (offline '
      'evaluation, whose schedule must not depend on timing)', low=0.0, high=1024.0),
    S('vignetting', 'off', "the lenses' radial fall-off, estimated from the overlaps with the exposure: 'off' "
      "(reported in /diagnostics only) or 'correct' (divided out of the layers in the gains' pass)",
      choices=VIGNETTING),
    S('render_threads', 2, 'threads one render may use (seams, low bands and fusion rows in parallel; the '
      'output does not depend on it)', low=1, high=64),
    S('layer_builds', 'background', "where an accepted state change's layers and warp plans are built: "
      "'background' (a nice'd thread; installed at a later render, so the render keeps its time) or 'render' "
      "(on the render thread before the accepting group's render: the paper's order, used by evaluate)",
      choices=LAYER_BUILDS),
    S('deadline_ms', 45.0, 'render budget (ms): after a render over it the next renders drop optional work in '
      'order (the 120 px seam try, then seam searches where the last path still fits, then margin strips; '
      'core.formation.runtime.render_budget); 0 = never degrade', low=0.0, high=10000.0),
    S('seam_reuse_difference', 0.02, 'degraded renders keep a seam path while the colour difference along it '
      '(mean |RGB difference| / 255) is at most this much above its value when the path was found', low=0.0,
      high=1.0),
    S('seam_every', 4, 'seams are searched on every N-th render; the renders between keep each overlap\'s last '
      'path while it still fits (seam_reuse_difference), else search it; 1 = every render (offline evaluation)',
      low=1, high=1000),
    S('late_after_s', 0.1, 'an output later than this after its group was complete counts as late (s)',
      low=0.0, high=3600.0),
    S('bank_cache_dir', '', 'on-disk cache of the projection bank; empty = memory only'),
    S('memory_limit_mb', 0, 'refuse to start when the memory model (core.pipeline.memory_model) needs more '
      'than this (MiB); 0 = 80 % of the memory available at start-up', low=0, high=10**9),
    S('diagnostics_period_s', 1.0, 'period of /diagnostics (s)', low=0.01, high=3600.0),
    S('hardware_id', '', 'hardware_id of the diagnostics; empty = the camchain file name'),
    S('warn_rate_fraction', 0.95, 'diagnostics WARN when the output rate falls below this fraction of the input',
      low=0.0, high=1.0),
    S('warn_drop_percent', 1.0, 'diagnostics WARN above this share of dropped groups (%, last 5 s)', low=0.0,
      high=100.0),
    S('error_no_output_s', 1.0, 'diagnostics ERROR when images arrive but no ERP was published for this long (s), '
      'with the reason: all images rejected, no complete group, or rendering stalled', low=0.01, high=3600.0),
    S('state_stale_s', 10.0, 'diagnostics WARN when a state job is waiting and none has finished for this long '
      '(s): starved job processes; the age of each job kind\'s last update is reported', low=0.1, high=86400.0),
)
del S
SETTINGS: dict[str, Setting] = {s.name: s for s in STITCHER_SETTINGS}
RUNTIME_SETTINGS = tuple(s.name for s in STITCHER_SETTINGS if s.runtime)
# the offline schedule (evaluation, replay --fast): every group at full quality whatever the machine's
# speed, accepted layers at the accepting group, the jobs at normal priority with no CPU budget (they
# are waited for: lowering them only slows the run down where other software takes the CPU)
OFFLINE_SCHEDULE = {'deadline_ms': 0.0, 'seam_every': 1, 'layer_builds': 'render', 'job_cpu_cores': 0.0,
                    'job_priority': '0'}
NODE_KEYS = ('/**/stitcher', 'stitcher', '/stitcher', '/**')  # params-file keys of the stitcher's parameters


def markdown_rows(settings: tuple[Setting, ...]) -> list[str]:
    """README table rows of a node's parameters: name, default, runtime, range or choices, description."""
    def cell(value) -> str:
        text = '""' if value == '' else str(value).lower() if isinstance(value, bool) else str(value)
        return text.replace('|', '\\|')

    rows = []
    for s in settings:
        allowed = s.allowed()
        bounds = (', '.join(a or "''" for a in allowed) if allowed is not None
                  else f'{s.low:g} .. {s.high:g}' if s.low is not None else '')
        rows.append(f"| `{s.name}` | {cell(s.default)} | {'yes' if s.runtime else ''} | {bounds} | "
                    f'{cell(s.description)} |')
    return rows


def defaults() -> dict:
    return {s.name: (list(s.default) if isinstance(s.default, list) else s.default) for s in STITCHER_SETTINGS}


def resolve(overrides: Mapping[str, Any] | None = None, source: str = 'settings') -> dict:
    """Defaults updated by `overrides`, every value checked; an unknown key is an error naming it."""
    settings = defaults()
    for key, value in dict(overrides or {}).items():
        if key not in SETTINGS:
            raise ValueError(f'{source}: unknown stitcher parameter {key!r}')
        settings[key] = SETTINGS[key].check(value, source)
    if 0 < settings['max_future_s'] <= settings['sync_tolerance_s']:
        raise ValueError(f"{source}: max_future_s ({settings['max_future_s']}) must exceed sync_tolerance_s "
                         f"({settings['sync_tolerance_s']}) or be 0")
    mounting_from_setting(settings['rig_mounting'], f'{source}: rig_mounting')
    return settings


def read_params_file(path: str | Path) -> dict:
    """The stitcher's parameters in a ROS 2 params file (``stitcher:``, ``/stitcher:`` or ``/**:``
    node key, then ``ros__parameters``), checked; an unknown key names the key and the file."""
    data, _ = load_yaml_file(path, what='parameters')  # bounded: aliases, nesting, size, duplicate keys
    if not isinstance(data, dict):
        raise ValueError(f'{path}: expected a mapping of node names')
    key = next((k for k in NODE_KEYS if k in data), None)
    if key is None:
        raise ValueError(f"{path}: no stitcher parameters (expected a node key {', '.join(NODE_KEYS)} with "
                         'ros__parameters under it)')
    if not isinstance(data[key], dict) or 'ros__parameters' not in data[key]:
        raise ValueError(f'{path}: {key}: no ros__parameters (a ROS 2 params file is {key}: ros__parameters: '
                         '{name: value}; the node would not read this file)')
    params = data[key]['ros__parameters']
    if not isinstance(params, dict):
        raise ValueError(f'{path}: ros__parameters must be a mapping')
    resolve(params, str(path))
    return dict(params)
