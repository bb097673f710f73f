"""Evaluation metrics of the paper (Sec. V-A) that need no external models, one module per concept:

- alignment: true overlap misalignment and the flow from the true ERP (synthetic), mutual AKAZE
  matches between the unblended layers, the accepted radius against the true band depth;
- summaries: per-frame median and P90 of per-overlap errors, summarized over a sequence;
- colour: seam RGB difference and CIEDE2000 along the seam paths;
- lines: final-ERP line continuity across the seam bands;
- policies: the temporal-policy ablation (switches, accelerated / confirmed, suppression);
- tears: where a layer's remap steps in the source image without an edge there (no ground truth).

The tables import them from here.
"""
from openpano_ros.evaluation.metrics.alignment import (band_rows, true_overlap_misalignment, true_erp_flow_misalignment,
                                                       akaze_overlap_errors, radius_depth_error)
from openpano_ros.evaluation.metrics.summaries import worst_overlap_p90, frame_summary, sequence_summary, nan_median
from openpano_ros.evaluation.metrics.colour import (seam_colour_pairs, seam_rgb_difference, seam_colour_differences,
                                                    rgb_to_lab, ciede2000)
from openpano_ros.evaluation.metrics.lines import (LineParams, UnitCount, LineContinuity, pooled_continuity,
                                                   per_output_continuity)
from openpano_ros.evaluation.metrics.tears import tear_share
from openpano_ros.evaluation.metrics.policies import rebased_candidate, replay_policies, PolicyAblation, policy_ablation

__all__ = ['LineContinuity', 'LineParams', 'PolicyAblation', 'UnitCount', 'akaze_overlap_errors', 'band_rows',
           'ciede2000', 'frame_summary', 'nan_median', 'per_output_continuity', 'policy_ablation', 'pooled_continuity',
           'radius_depth_error', 'rebased_candidate', 'replay_policies', 'rgb_to_lab', 'seam_colour_differences',
           'seam_colour_pairs', 'seam_rgb_difference', 'sequence_summary', 'tear_share', 'true_erp_flow_misalignment',
           'true_overlap_misalignment', 'worst_overlap_p90']
