"""Evaluation metrics of the paper (Sec. V-A) that need no external models.

- `true_overlap_misalignment`: on the synthetic rig, for ERP pixels of the overlap bands where
  both layers are valid, the ERP distance between the true scene points the two layers show
  (each layer pixel is traced through its camera into the scene). Zero for a perfect warp.
  The bands are fixed: the overlap's 72-px half-band (at W = 1280) between elevations of
  +-60 degrees, since towards the poles ERP columns shrink to nothing and pixel distances there
  say little about visible misalignment.
- `true_erp_flow_misalignment`: on the synthetic rig, the dense optical flow from the true ERP to
  the output in the same bands, where the true ERP has texture: the misalignment a user sees
  against the true panorama (its floor at the true depth is the flow's own, ~0.1 px).
- `akaze_overlap_errors`: the paper's geometry metric, mutual AKAZE matches between the two
  unblended layers inside the same fixed bands; the error is the match's ERP displacement
  (matches displaced by more than `max_error_px`, 64 px at W = 1280, are mismatches and dropped).
- `frame_summary` / `sequence_summary`: per-frame median and P90, summarized by their medians.
- `seam_rgb_difference`: mean absolute RGB difference of the two layers along the seam paths;
  `seam_colour_differences` gives it together with the mean CIEDE2000 (`ciede2000`, vectorized,
  tested against scikit-image's `deltaE_ciede2000`; `rgb_to_lab` is sRGB / D65 like skimage).
- `worst_overlap_p90`: the largest per-overlap P90 of one frame (Table cross-site "Worst P90").
- `LineContinuity`: final-ERP line continuity across four fixed seam bands (definition in the
  class docstring), `pooled_continuity` / `per_output_continuity` pool its unit counts.
- `replay_policies` / `policy_ablation`: the same radius scores through the three temporal
  policies (Table adaptive-state): switches, accelerated / confirmed, suppression.
- `radius_depth_error`: on the synthetic rig, accepted radius against the true band depth.
- `tear_share`: the share of band pixels where a layer's remap jumps in the source image without an
  edge there (no ground truth needed; definition in the tears module).

One module per concept (alignment, summaries, colour, lines, policies, tears); the tables
import them from here.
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
