"""VOC all-points average precision over detections pooled from many scenes.

The NeRF-RPN protocol (reference notes, section 7): pool the detections of all scenes and
sort them by descending score; each detection takes the GT box of its own scene with which
it has the highest IoU; it is a true positive if that IoU is ``> t`` (strict) and that GT has
not been taken by an earlier detection, otherwise a false positive. Detections in scenes
without GT are false positives. The number of positives is the number of all GT boxes.
Precision is made monotone by its envelope from the right and AP is the sum over recall
steps of (recall step) x (envelope precision).

Ties: detections with equal scores keep a fixed order, by scene index and then by rank
within the scene (stable sorts throughout); a detection whose IoU ties between GTs takes
the GT of lowest index.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def voc_average_precision(recall, precision) -> float:
    """All-points VOC AP from a precision/recall curve.

    Args:
      recall: (D,) recall after each detection in rank order (non-decreasing, in [0, 1]).
      precision: (D,) precision after each detection.

    Returns:
      sum_i (r_i - r_{i-1}) * max_{j >= i} p_j over the points where recall changes, with
      r_0 = 0 (the curve is closed by (0, 0) on the left and (1, 0) on the right).
    """
    recall = np.asarray(recall, np.float64)
    precision = np.asarray(precision, np.float64)
    if recall.shape != precision.shape or recall.ndim != 1:
        raise ValueError(
            f"voc_average_precision: expected two (D,) arrays, found {recall.shape} and "
            f"{precision.shape}"
        )
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    envelope = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * envelope[steps + 1]))


def average_precision_from_hits(is_true_positive, num_gt: int) -> float:
    """VOC AP of detections in rank order given which are true positives.

    Args:
      is_true_positive: (D,) bool, detections sorted by descending score.
      num_gt: number of GT boxes (positives); NaN is returned when it is 0.
    """
    hits = np.asarray(is_true_positive, bool)
    if num_gt == 0:
        return float("nan")
    tp = np.cumsum(hits)
    fp = np.cumsum(~hits)
    return voc_average_precision(tp / num_gt, tp / np.maximum(tp + fp, 1))


def pooled_average_precision(
    scores: Sequence[np.ndarray],
    ious: Sequence[np.ndarray],
    thresholds: Sequence[float],
) -> dict[float, float]:
    """AP at each IoU threshold of the detections of all scenes pooled together.

    Args:
      scores: per scene, (D_i,) detection scores.
      ious: per scene, (D_i, G_i) IoU of the scene's detections against its GT boxes.
      thresholds: IoU thresholds t; a detection can be a true positive only if IoU > t.

    Returns:
      {t: AP} with AP in [0, 1], NaN for every t when there is no GT box at all.
    """
    best_iou, best_gt, offset = [], [], 0
    for scene_ious in ious:
        num_det, num_gt = scene_ious.shape
        if num_gt == 0:
            best_iou.append(np.full(num_det, -np.inf))
            best_gt.append(np.full(num_det, -1, np.int64))
        else:
            best_iou.append(np.max(scene_ious, axis=1).astype(np.float64))
            best_gt.append(np.argmax(scene_ious, axis=1) + offset)
        offset += num_gt
    total_gt = offset
    all_scores = np.concatenate([np.asarray(s, np.float64) for s in scores] + [np.zeros(0)])
    order = np.argsort(-all_scores, kind="stable")  # ties keep (scene, rank) order
    best_iou = np.concatenate(best_iou + [np.zeros(0)])[order]
    best_gt = np.concatenate(best_gt + [np.zeros(0, np.int64)])[order]

    result = {}
    for t in thresholds:
        candidates = np.flatnonzero(best_iou > t)
        # Of the candidates that claim one GT, only the first in rank order is a hit.
        _, first = np.unique(best_gt[candidates], return_index=True)
        hits = np.zeros(order.size, bool)
        hits[candidates[first]] = True
        result[t] = average_precision_from_hits(hits, total_gt)
    return result
