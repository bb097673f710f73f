"""Evaluation metrics of the paper (Sec. V-A) that need no external models, one module per concept.

- alignment: true overlap misalignment and the flow from the true ERP (synthetic), mutual AKAZE
  matches between the unblended layers, the accepted radius against the true band depth;
- summaries: per-frame median and P90 of per-overlap errors, summarized over a sequence;
- colour: seam RGB difference and CIEDE2000 along the seam paths;
- lines: final-ERP line continuity across the seam bands;
- policies: the temporal-policy ablation (switches, accelerated / confirmed, suppression);
- tears: where a layer's remap steps in the source image without an edge there (no ground truth).

The tables import them from here.
"""
from openpano_ros.evaluation.metrics.alignment import (
    akaze_overlap_errors,
    band_rows,
    radius_depth_error,
    true_erp_flow_misalignment,
    true_overlap_misalignment,
)
from openpano_ros.evaluation.metrics.colour import (
    ciede2000,
    rgb_to_lab,
    seam_colour_differences,
    seam_colour_pairs,
    seam_rgb_difference,
)
from openpano_ros.evaluation.metrics.lines import (
    LineContinuity,
    LineParams,
    UnitCount,
    per_output_continuity,
    pooled_continuity,
)
from openpano_ros.evaluation.metrics.policies import PolicyAblation, policy_ablation, rebased_candidate, replay_policies
from openpano_ros.evaluation.metrics.summaries import frame_summary, nan_median, sequence_summary, worst_overlap_p90
from openpano_ros.evaluation.metrics.tears import tear_share

__all__ = ['LineContinuity', 'LineParams', 'PolicyAblation', 'UnitCount', 'akaze_overlap_errors', 'band_rows',
           'ciede2000', 'frame_summary', 'nan_median', 'per_output_continuity', 'policy_ablation', 'pooled_continuity',
           'radius_depth_error', 'rebased_candidate', 'replay_policies', 'rgb_to_lab', 'seam_colour_differences',
           'seam_colour_pairs', 'seam_rgb_difference', 'sequence_summary', 'tear_share', 'true_erp_flow_misalignment',
           'true_overlap_misalignment', 'worst_overlap_p90']
