"""Synthetic rigs and scenes with ground truth (true depth, true panorama), below both the ROS layer
(the synthetic camera source) and evaluation: scene configuration (config), primitives, the field
and close scenes, ray casting (tracer), trajectories, rendering into any rig (renderer), the
sequence cache (each camera at its trigger time), and the rig's own body painted into its views
with its true mask (body; the mask maker's sequences in rig_body, and the `rig_body` scene kind).
"""
from openpano_ros.sim.body import body_view
from openpano_ros.sim.cache import default_cache_dir, load_or_render_sequence, sequence_key
from openpano_ros.sim.config import (
    CLOSE_SCENE_KINDS,
    EXPOSURE_PHOTOMETRIC,
    FIELD_PHOTOMETRIC,
    NEAR_DISTANCES,
    OVERLAP_AZIMUTHS_DEG,
    PHOTOMETRY,
    SCENE_KINDS,
    STAMP0_NS,
    WALKERS_TRIGGER_OFFSETS_S,
    Photometric,
    SceneConfig,
    SyntheticGroup,
)
from openpano_ros.sim.field_scenes import far_background, obstacle_depth, occludes
from openpano_ros.sim.renderer import render_true_erp, render_views
from openpano_ros.sim.rig_body import RigBodySequence, rig_body_sequence
from openpano_ros.sim.tracer import SyntheticScene
from openpano_ros.sim.trajectory import camera_pose, scene_motion, trajectory

__all__ = ['CLOSE_SCENE_KINDS', 'EXPOSURE_PHOTOMETRIC', 'FIELD_PHOTOMETRIC', 'NEAR_DISTANCES',
           'OVERLAP_AZIMUTHS_DEG', 'PHOTOMETRY', 'Photometric', 'RigBodySequence', 'SCENE_KINDS', 'STAMP0_NS',
           'SceneConfig', 'SyntheticGroup', 'SyntheticScene', 'WALKERS_TRIGGER_OFFSETS_S', 'body_view',
           'camera_pose', 'default_cache_dir', 'far_background', 'load_or_render_sequence', 'obstacle_depth',
           'occludes', 'render_true_erp', 'render_views', 'rig_body_sequence', 'scene_motion', 'sequence_key',
           'trajectory']
