"""Proposal metrics of the NeRF-RPN protocol: recall at top K, AR and VOC AP.

`evaluate_proposals` takes per-scene proposals, scores and GT boxes (voxel units, the
`nerfrpn_jax.boxes` convention) and returns a dict of metrics; `format_table` prints it.
"""

from nerfrpn_jax.evaluation.average_precision import (
    average_precision_from_hits,
    pooled_average_precision,
    voc_average_precision,
)
from nerfrpn_jax.evaluation.metrics import (
    AR_THRESHOLDS,
    PAPER_IOU_THRESHOLDS,
    PAPER_TOP_KS,
    blocked_rotated_iou_3d,
    evaluate_proposals,
    threshold_tag,
)
from nerfrpn_jax.evaluation.recall import greedy_match_ious, recall_at
from nerfrpn_jax.evaluation.table import format_table
