"""Yaw accuracy of proposals (issue 14): for each GT box, the yaw error of its best-IoU
proposal among the top K, split into axis-aligned, rotated and rotated elongated GT boxes.

Boxes are (N, 7) in any one consistent unit (voxels in the protocol), `nerfrpn_jax.boxes`
convention; yaws are compared modulo 90 degrees, because a box is the same box as
``(l, w, theta + pi/2)``.

* a GT box is *rotated* when its yaw is farther than `ROTATED_DEG` from every axis;
* it is *elongated* when its footprint's long side is at least `ELONGATED` times its short one:
  a round object (plant, lamp, pouf) has a square box whose labelled yaw nothing in the grid
  shows, so its yaw error says little.
"""

from __future__ import annotations

import numpy as np

from nerfrpn_jax.boxes import yaw_from_axis
from nerfrpn_jax.evaluation.metrics import blocked_rotated_iou_3d

ROTATED_DEG = 10.0
ELONGATED = 1.2
YAW_TOP_K = 100


def axis_distance_deg(theta) -> np.ndarray:
    """Degrees from the nearest axis direction, in [0, 45]."""
    return np.degrees(yaw_from_axis(np.asarray(theta, np.float64)))


def best_proposal_yaw(boxes, gt, top_k: int = YAW_TOP_K) -> np.ndarray:
    """(G, 4) per GT box of one scene: the yaw error (degrees, modulo 90; NaN without proposals)
    of its best-IoU proposal among the first ``top_k`` of ``boxes`` (ranked), that IoU, the GT's
    distance from the axes (degrees) and its footprint aspect (long / short side).

    Args:
      boxes: (P, 7) proposals, best first.
      gt: (G, 7) ground-truth boxes.
    """
    gt = np.asarray(gt, np.float64).reshape(-1, 7)
    top = np.asarray(boxes, np.float64).reshape(-1, 7)[:top_k]
    axis = axis_distance_deg(gt[:, 6])
    aspect = np.maximum(gt[:, 3], gt[:, 4]) / np.maximum(np.minimum(gt[:, 3], gt[:, 4]), 1e-9)
    if not len(gt):
        return np.zeros((0, 4))
    if not len(top):
        return np.column_stack([np.full(len(gt), np.nan), np.zeros(len(gt)), axis, aspect])
    iou = blocked_rotated_iou_3d(top, gt)  # (P, G)
    best = iou.argmax(axis=0)
    error = axis_distance_deg(top[best, 6] - gt[:, 6])
    return np.column_stack([error, iou[best, np.arange(len(gt))], axis, aspect])


def yaw_summary(rows: np.ndarray) -> dict:
    """{"axis_aligned" | "rotated" | "rotated_elongated": {"boxes", "median_yaw_error_deg",
    "mean_best_iou", "recall_50"}} from the concatenated `best_proposal_yaw` rows of a set of
    scenes (None where a group is empty)."""
    rows = np.asarray(rows, np.float64).reshape(-1, 4)
    out = {}
    rotated = rows[:, 2] > ROTATED_DEG
    for name, mask in (("axis_aligned", ~rotated), ("rotated", rotated),
                       ("rotated_elongated", rotated & (rows[:, 3] >= ELONGATED))):
        sel = rows[mask]
        out[name] = {
            "boxes": int(mask.sum()),
            "median_yaw_error_deg": float(np.nanmedian(sel[:, 0])) if len(sel) else None,
            "mean_best_iou": float(sel[:, 1].mean()) if len(sel) else None,
            "recall_50": float((sel[:, 1] >= 0.5).mean()) if len(sel) else None,
        }
    return out
