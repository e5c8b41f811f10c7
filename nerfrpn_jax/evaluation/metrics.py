"""`evaluate_proposals`: the NeRF-RPN proposal metrics (recall, AR and AP) over many scenes.

The protocol (reference notes, section 7), per scene: rank the proposals by descending score
(stable: equal scores keep their input order), keep the top K, and compute one IoU matrix
(top max(top_ks) proposals x GT boxes) that every K and every threshold reuses.

* Recall@t, top K: Detectron-style greedy one-to-one matching of the top K
  (`nerfrpn_jax.evaluation.recall`), pooled over scenes: #(GT with matched IoU >= t) / #GT.
  A scene with GT but no proposals counts its GTs as missed (the reference code drops such
  scenes from the denominator; we count them and report ``num_scenes_without_proposals``).
  A scene without GT adds nothing to recall.
* AR, top K: mean of Recall@t over t = 0.25, 0.30, ..., 0.95 (15 thresholds).
* AP@t: VOC all-points AP of the top max(top_ks) proposals of every scene pooled together,
  true positive only if IoU > t (strict) (`nerfrpn_jax.evaluation.average_precision`).
  Equal scores in the pooled list keep the order (scene index, rank in the scene), so the
  result does not depend on the sort algorithm, but can on the order of the scenes.

Keys of the returned dict (all values are fractions in [0, 1], not percent; NaN when the
whole set has no GT box). ``NN`` is the threshold in hundredths (``25`` for 0.25, ``50``
for 0.5), K each entry of ``top_ks``, and the headline keys use K_max = max(top_ks):

* ``recall_NN``, ``ap_NN``, ``ar``: at K_max (the paper's tables: top 2500).
* ``recall_NN_topK``, ``ar_topK``: for every K, e.g. ``recall_50_top300``.
* ``num_scenes``, ``num_gt``, ``num_proposals`` (proposals evaluated, at most K_max a
  scene), ``num_scenes_without_proposals``, ``num_scenes_without_gt`` (ints).
* ``top_ks`` (sorted list), ``iou_thresholds`` (list), ``ar_thresholds`` (list).
* ``per_scene_num_gt`` (list of int) and ``per_scene_recall_NN`` (list of float at K_max,
  NaN for scenes without GT): for finding the scenes that pull recall down.

Everything in the dict is a plain Python value (JSON-serialisable, NaN aside).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from nerfrpn_jax import boxes as box_lib
from nerfrpn_jax.evaluation.average_precision import pooled_average_precision
from nerfrpn_jax.evaluation.recall import greedy_match_ious, recall_at

PAPER_TOP_KS = (300, 1000, 2500)
PAPER_IOU_THRESHOLDS = (0.25, 0.5)
# 0.25, 0.30, ..., 0.95: each the float nearest to the two-decimal value.
AR_THRESHOLDS = tuple(round(0.25 + 0.05 * i, 2) for i in range(15))

IOU_ROW_BLOCK = 512  # proposals per rotated_iou_3d call in `blocked_rotated_iou_3d`
IOU_MIN_GT_BUCKET = 16  # ... whose GT count is padded to a power of two at least this

IouFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def threshold_tag(threshold: float) -> str:
    """Key suffix of an IoU threshold: 0.25 -> ``"25"``, 0.5 -> ``"50"``."""
    return f"{int(round(threshold * 100)):02d}"


def evaluate_proposals(
    pred_boxes: Sequence,
    pred_scores: Sequence,
    gt_boxes: Sequence,
    *,
    top_ks: Sequence[int] = PAPER_TOP_KS,
    iou_thresholds: Sequence[float] = PAPER_IOU_THRESHOLDS,
    iou_fn: IouFn | None = None,
) -> dict:
    """Recall, AR and AP of region proposals over a set of scenes (NeRF-RPN protocol).

    Args:
      pred_boxes: one entry per scene, (P_i, 7) proposals ``(x, y, z, w, l, h, theta)`` in
        VOXELS (the `nerfrpn_jax.boxes` convention); an empty array for no proposals.
      pred_scores: one entry per scene, (P_i,) finite scores, higher is more confident.
      gt_boxes: one entry per scene, (G_i, 7) GT boxes, same convention and units.
      top_ks: proposal budgets K for recall; AP and the headline keys use max(top_ks).
      iou_thresholds: thresholds for ``recall_NN`` and ``ap_NN`` (each in (0, 1)).
      iou_fn: ``(a (N, 7), b (M, 7)) -> (N, M)`` IoU, called once per scene that has
        proposals and GT. Default: `nerfrpn_jax.boxes.rotated_iou_3d` (full rotated 3D
        IoU) through `blocked_rotated_iou_3d`, which feeds it fixed shapes. That IoU is
        float32: a pair whose exact IoU equals a threshold can land one rounding step on
        either side of it (the comparisons themselves are in float64).

    Returns:
      A dict of plain Python values; the keys are listed in the module docstring.

    Raises:
      ValueError: mismatched numbers of scenes, a bad box array (shape, non-finite value,
        negative size), scores whose length differs from the scene's boxes or that are
        not finite, bad ``top_ks`` / ``iou_thresholds``, or an IoU matrix of the wrong
        shape or outside [0, 1].
    """
    scenes = _validate_scenes(pred_boxes, pred_scores, gt_boxes)
    top_ks = _validate_top_ks(top_ks)
    iou_thresholds = _validate_thresholds(iou_thresholds)
    iou_fn = blocked_rotated_iou_3d if iou_fn is None else iou_fn
    k_max = top_ks[-1]

    ranked_scores, iou_matrices = [], []
    matched = {k: [] for k in top_ks}  # per K: per scene (G_i,) matched IoU
    for index, (boxes, scores, gts) in enumerate(scenes):
        order = np.argsort(-scores.astype(np.float64), kind="stable")[:k_max]
        ious = _iou_matrix(iou_fn, boxes[order], gts, index)
        ranked_scores.append(scores[order])
        iou_matrices.append(ious)
        full = greedy_match_ious(ious)
        for k in top_ks:
            # A budget at or above the scene's count sees the same proposals as K_max.
            matched[k].append(full if k >= len(order) else greedy_match_ious(ious[:k]))

    num_gt = [len(gts) for _, _, gts in scenes]
    metrics = {
        "num_scenes": len(scenes),
        "num_gt": int(sum(num_gt)),
        "num_proposals": int(sum(len(s) for s in ranked_scores)),
        "num_scenes_without_proposals": sum(len(b) == 0 for b, _, _ in scenes),
        "num_scenes_without_gt": sum(g == 0 for g in num_gt),
        "top_ks": list(top_ks),
        "iou_thresholds": list(iou_thresholds),
        "ar_thresholds": list(AR_THRESHOLDS),
        "per_scene_num_gt": num_gt,
    }
    for k in top_ks:
        pooled = np.concatenate(matched[k] + [np.zeros(0)])
        for t in iou_thresholds:
            metrics[f"recall_{threshold_tag(t)}_top{k}"] = recall_at(pooled, t)
        metrics[f"ar_top{k}"] = _mean_recall(pooled, AR_THRESHOLDS)
    for t in iou_thresholds:
        tag = threshold_tag(t)
        metrics[f"recall_{tag}"] = metrics[f"recall_{tag}_top{k_max}"]
        metrics[f"per_scene_recall_{tag}"] = [recall_at(m, t) for m in matched[k_max]]
    metrics["ar"] = metrics[f"ar_top{k_max}"]
    for t, ap in pooled_average_precision(ranked_scores, iou_matrices, iou_thresholds).items():
        metrics[f"ap_{threshold_tag(t)}"] = ap
    return metrics


def blocked_rotated_iou_3d(boxes, gts) -> np.ndarray:
    """`nerfrpn_jax.boxes.rotated_iou_3d` on fixed shapes, so jit compiles only a few.

    rotated_iou_3d compiles once per (N, M) shape (about 2 s on a CPU), and every scene
    has its own proposal and GT counts. Here the proposals go in blocks of
    `IOU_ROW_BLOCK` rows and the GT count is padded to a power of two (at least
    `IOU_MIN_GT_BUCKET`); padding repeats the first box and is cut off again.

    Args:
      boxes: (N, 7) proposals, N >= 1.
      gts: (M, 7) GT boxes, M >= 1, same units.

    Returns:
      (N, M) float32 IoU, equal to ``rotated_iou_3d(boxes, gts)``.
    """
    boxes = np.asarray(boxes, np.float32)
    gts = np.asarray(gts, np.float32)
    num_rows, num_gt = len(boxes), len(gts)
    gt_bucket = max(IOU_MIN_GT_BUCKET, 1 << (num_gt - 1).bit_length())
    gts_padded = _pad_rows(gts, gt_bucket)
    blocks = []
    for start in range(0, num_rows, IOU_ROW_BLOCK):
        block = _pad_rows(boxes[start : start + IOU_ROW_BLOCK], IOU_ROW_BLOCK)
        blocks.append(np.asarray(box_lib.rotated_iou_3d(block, gts_padded)))
    return np.concatenate(blocks, axis=0)[:num_rows, :num_gt]


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """Pads (n, 7) to (rows, 7) with copies of row 0."""
    return np.concatenate([x, np.repeat(x[:1], rows - len(x), axis=0)], axis=0)


def _mean_recall(matched_ious: np.ndarray, thresholds: Sequence[float]) -> float:
    if matched_ious.size == 0:
        return float("nan")
    return float(np.mean([recall_at(matched_ious, t) for t in thresholds]))


def _iou_matrix(iou_fn: IouFn, boxes: np.ndarray, gts: np.ndarray, scene: int) -> np.ndarray:
    """(P, G) float64 IoU of a scene's ranked proposals against its GT, checked."""
    shape = (len(boxes), len(gts))
    if 0 in shape:
        return np.zeros(shape, np.float64)
    ious = np.asarray(iou_fn(boxes, gts), np.float64)
    if ious.shape != shape:
        raise ValueError(f"scene {scene}: iou_fn returned shape {ious.shape}, expected {shape}")
    tol = 1e-4  # float32 IoU kernels may overshoot [0, 1] by rounding
    if not np.all(np.isfinite(ious)) or ious.min() < -tol or ious.max() > 1 + tol:
        raise ValueError(
            f"scene {scene}: iou_fn returned values outside [0, 1] (min {np.nanmin(ious)}, "
            f"max {np.nanmax(ious)}, finite: {bool(np.all(np.isfinite(ious)))})"
        )
    return ious


def _validate_scenes(pred_boxes, pred_scores, gt_boxes):
    """Checks the per-scene inputs; returns [(boxes (P, 7), scores (P,), gts (G, 7))]."""
    lengths = {"pred_boxes": len(pred_boxes), "pred_scores": len(pred_scores), "gt_boxes": len(gt_boxes)}
    if len(set(lengths.values())) != 1:
        found = ", ".join(f"{name} {n}" for name, n in lengths.items())
        raise ValueError(f"evaluate_proposals: need one entry per scene in each list, found {found}")
    scenes = []
    for i, (boxes, scores, gts) in enumerate(zip(pred_boxes, pred_scores, gt_boxes)):
        boxes = _box_array(boxes, f"pred_boxes[{i}] (scene {i})")
        gts = _box_array(gts, f"gt_boxes[{i}] (scene {i})")
        scores = np.asarray(scores)
        name = f"pred_scores[{i}] (scene {i})"
        if scores.ndim != 1:
            raise ValueError(f"{name}: expected shape (P,), found {scores.shape}")
        if not np.issubdtype(scores.dtype, np.number) or np.issubdtype(scores.dtype, np.complexfloating):
            raise ValueError(f"{name}: expected real numbers, found dtype {scores.dtype}")
        if len(scores) != len(boxes):
            raise ValueError(f"{name}: expected {len(boxes)} scores (one per box), found {len(scores)}")
        bad = np.flatnonzero(~np.isfinite(scores))
        if bad.size:
            raise ValueError(f"{name}: non-finite score at index {bad[0]}: {scores[bad[0]]}")
        scenes.append((boxes, scores, gts))
    return scenes


def _box_array(boxes, name: str) -> np.ndarray:
    """A (N, 7) box array; an empty list ``[]`` is taken as (0, 7)."""
    arr = np.asarray(boxes)
    if arr.shape == (0,):
        return np.zeros((0, box_lib.BOX_DIM), np.float64)
    arr = box_lib.validate_boxes(arr, name)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected shape (N, {box_lib.BOX_DIM}), found {arr.shape}")
    return arr


def _validate_top_ks(top_ks) -> tuple[int, ...]:
    ks = tuple(top_ks)
    if not ks or any(isinstance(k, bool) or int(k) != k or k < 1 for k in ks) or len(set(ks)) != len(ks):
        raise ValueError(f"top_ks: expected distinct positive integers, found {ks}")
    return tuple(sorted(int(k) for k in ks))


def _validate_thresholds(thresholds) -> tuple[float, ...]:
    ts = tuple(float(t) for t in thresholds)
    if not ts or any(not 0.0 < t < 1.0 for t in ts):
        raise ValueError(f"iou_thresholds: expected values in (0, 1), found {ts}")
    tags = [threshold_tag(t) for t in ts]
    if len(set(tags)) != len(tags):
        raise ValueError(f"iou_thresholds: {ts} give duplicate key suffixes {tags}")
    return ts
