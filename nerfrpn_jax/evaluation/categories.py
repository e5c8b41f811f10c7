"""Per-category detection metrics: VOC AP per class, their mean, and a confusion table.

Categories are integer ids ``1..K`` (0 = background, never a GT or a prediction here; GT ids
< 1 mean "no label" and such boxes take part in no class). As mmdetection3d's indoor
evaluation (``indoor_eval.eval_det_cls``), each class is evaluated on its own: the detections
predicted as class k (all scenes pooled, by descending score) against the GT boxes of class k
only; a detection takes the class-k GT of its scene with the highest IoU and is a true
positive when that IoU is ``> t`` (strict) and the GT is not yet taken, else a false positive
(`average_precision.pooled_average_precision` on the class's rows and columns). A detection
therefore counts for a class only when its predicted category matches the GT's. Classes with
no GT box in the whole set have AP NaN and are left out of the mean (``map_<t>``); classes
with GT but no detection have AP 0.

Confusion table (`confusion_matrix`): class-agnostic matching at IoU ``> t`` in the AP order
(pooled, descending score, each detection to its argmax-IoU GT if still free); row = the GT's
category, column = the matched detection's predicted category, the last column counts GT boxes
left unmatched ("missed"). Labelled GT only.

Inputs are per-scene arrays with the IoU matrices precomputed (`metrics.blocked_rotated_iou_3d`),
so the functions are pure numpy and hand-checkable.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nerfrpn_jax.evaluation.average_precision import pooled_average_precision
from nerfrpn_jax.evaluation.metrics import threshold_tag


def _check(scores, labels, gt_labels, ious):
    if not len(scores) == len(labels) == len(gt_labels) == len(ious):
        raise ValueError(f"per-category metrics: need one entry per scene in every argument, found "
                         f"{len(scores)}, {len(labels)}, {len(gt_labels)}, {len(ious)}")
    for i, (s, p, g, m) in enumerate(zip(scores, labels, gt_labels, ious)):
        if np.shape(m) != (len(s), len(g)) or len(p) != len(s):
            raise ValueError(f"per-category metrics: scene {i}: scores {np.shape(s)}, labels "
                             f"{np.shape(p)}, gt_labels {np.shape(g)} and ious {np.shape(m)} "
                             "do not fit (D,), (D,), (G,), (D, G)")


def per_category_ap(scores: Sequence[np.ndarray], labels: Sequence[np.ndarray],
                    gt_labels: Sequence[np.ndarray], ious: Sequence[np.ndarray], num_categories: int,
                    thresholds: Sequence[float] = (0.25, 0.5)) -> dict[float, np.ndarray]:
    """AP per category (module doc).

    Args:
      scores: per scene, (D_i,) detection scores. labels: per scene, (D_i,) predicted ids 1..K.
      gt_labels: per scene, (G_i,) GT ids (1..K; < 1 unlabelled). ious: per scene, (D_i, G_i).
      num_categories: K.

    Returns:
      {t: (K,) float64 AP of categories 1..K (index k - 1), NaN where the class has no GT}.
    """
    _check(scores, labels, gt_labels, ious)
    out = {float(t): np.full(num_categories, np.nan) for t in thresholds}
    for k in range(1, num_categories + 1):
        cls_scores, cls_ious = [], []
        for s, p, g, m in zip(scores, labels, gt_labels, ious):
            rows = np.asarray(p) == k
            cols = np.asarray(g) == k
            cls_scores.append(np.asarray(s, np.float64)[rows])
            cls_ious.append(np.asarray(m, np.float64).reshape(len(s), len(g))[rows][:, cols])
        for t, ap in pooled_average_precision(cls_scores, cls_ious, [float(t) for t in thresholds]).items():
            out[t][k - 1] = ap
    return out


def _agnostic_matches(scores, ious, t):
    """[(scene, detection, gt)] of the class-agnostic matching at IoU > t (module doc)."""
    entries = [(i, d) for i, s in enumerate(scores) for d in range(len(s))]
    flat = np.asarray([scores[i][d] for i, d in entries], np.float64)
    taken, pairs = set(), []
    for j in np.argsort(-flat, kind="stable"):
        i, d = entries[j]
        row = np.asarray(ious[i], np.float64)[d]
        if row.size == 0:
            continue
        g = int(np.argmax(row))
        if row[g] > t and (i, g) not in taken:
            taken.add((i, g))
            pairs.append((i, d, g))
    return pairs


def confusion_matrix(scores, labels, gt_labels, ious, num_categories: int, t: float = 0.25) -> np.ndarray:
    """(K, K + 1) int64 counts: row GT category k (index k - 1), column predicted category
    (index k - 1) of its matched detection, last column: unmatched (module doc)."""
    _check(scores, labels, gt_labels, ious)
    table = np.zeros((num_categories, num_categories + 1), np.int64)
    matched = set()
    for i, d, g in _agnostic_matches(scores, ious, t):
        gt, pred = int(gt_labels[i][g]), int(labels[i][d])
        if 1 <= gt <= num_categories:
            matched.add((i, g))
            table[gt - 1, pred - 1 if 1 <= pred <= num_categories else num_categories] += 1
    for i, g_labels in enumerate(gt_labels):
        for g, gt in enumerate(np.asarray(g_labels)):
            if 1 <= gt <= num_categories and (i, g) not in matched:
                table[gt - 1, num_categories] += 1
    return table


def category_metrics(scores, labels, gt_labels, ious, names: Sequence[str],
                     thresholds: Sequence[float] = (0.25, 0.5), confusion_iou: float = 0.25) -> dict:
    """Per-category AP, their means and the confusion table as a JSON-ready dict.

    Returns:
      ``map_<t>`` (mean over categories with GT; NaN when none), ``ap_per_category``
      {name: {"ap_<t>": AP, "num_gt": n}}, ``confusion`` {"iou": t, "rows": names,
      "columns": names + ["missed"], "counts": (K, K + 1) nested list}.
    """
    k = len(names)
    aps = per_category_ap(scores, labels, gt_labels, ious, k, thresholds)
    counts = np.zeros(k, np.int64)
    for g in gt_labels:
        g = np.asarray(g)
        counts += np.bincount(g[(g >= 1) & (g <= k)] - 1, minlength=k).astype(np.int64)
    out = {}
    for t, values in aps.items():
        present = values[~np.isnan(values)]
        out[f"map_{threshold_tag(t)}"] = float(np.mean(present)) if present.size else float("nan")
    out["ap_per_category"] = {
        name: {**{f"ap_{threshold_tag(t)}": float(aps[t][i]) for t in aps}, "num_gt": int(counts[i])}
        for i, name in enumerate(names)}
    table = confusion_matrix(scores, labels, gt_labels, ious, k, confusion_iou)
    out["confusion"] = {"iou": float(confusion_iou), "rows": list(names), "columns": list(names) + ["missed"],
                        "counts": table.tolist()}
    return out


def format_confusion(confusion: dict) -> str:
    """The confusion table of `category_metrics` as aligned text (GT rows, predicted columns)."""
    cols = confusion["columns"]
    width = max(len(c) for c in cols + confusion["rows"]) + 1
    lines = [f"confusion at IoU > {confusion['iou']:g} (rows: GT, columns: predicted)",
             " " * width + "".join(c[:width - 1].rjust(width) for c in cols)]
    for name, row in zip(confusion["rows"], confusion["counts"]):
        lines.append(name.ljust(width) + "".join(str(v).rjust(width) for v in row))
    return "\n".join(lines)
