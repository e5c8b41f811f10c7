"""Training targets of the second stage: RoI matching on rotated 3D IoU and seeded sampling.

Per scene (paper supplement; facts in reference-notes section 9):

* the RoI set is the RPN's proposals (``rois`` (N, 7) voxels, ``roi_valid`` (N,)) plus, when
  ``append_gt`` (default, as torchvision's RoI heads), the scene's GT boxes (valid where
  ``gt_mask``), so every GT has at least one foreground RoI: N' = N + M rows; beyond the
  paper, ``jitter_gt`` = J > 0 appends J jittered copies of every GT as well (`jitter_boxes`:
  turned by up to ``jitter_yaw_deg``, moved and resized by up to 10 %), N' = N + M (1 + J): the
  RPN's own RoIs of an object mostly share one yaw, so without them the head sees few RoIs
  whose yaw it must correct;
* each RoI's best GT by rotated 3D IoU (`nerfrpn_jax.boxes.rotated_iou_3d`); foreground when
  that IoU >= ``fg_iou`` (0.25), background when < ``bg_iou`` (default = ``fg_iou``: every other
  valid RoI, as the paper), ignored in between and where the RoI or GT row is invalid;
* ``num_samples`` (256) RoIs drawn uniformly from a `jax.random` key, at most
  ``positive_fraction`` (0.5) foreground, the rest background (`anchor_targets.sample_anchors`:
  foreground first, fewer where a scene lacks RoIs, unused slots masked);
* targets: objectness 1 / 0, box deltas of the matched GT in the RoI frame (`roi_coder`,
  zeros off the foreground), and categories: the matched GT's label for foreground RoIs, 0
  (background) for background RoIs.

Categories. ``gt_labels`` (M,) int holds 1..K for the K object categories; any value < 1 means
unknown. A foreground RoI has a category target only when its GT's label is known; background
RoIs have the target 0 only in scenes with labels (``has_labels``, default: the scene has a
valid GT with a known label). Scenes without label files (all -1, or ``gt_labels=None``) thus
train objectness and boxes only.

Static shapes throughout; vmapped over the batch; jit-compatible.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import rotated_iou_3d
from nerfrpn_jax.boxes.convention import wrap_angle
from nerfrpn_jax.models import roi_coder
from nerfrpn_jax.models.anchor_targets import (
    IGNORE,
    NEGATIVE,
    POSITIVE,
    ensure_gt_rows,
    sample_anchors,
)

PAPER_FG_IOU = 0.25
BACKGROUND = 0  # category index of background
_UNIT_BOX = jnp.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], jnp.float32)
JITTER_FRACTION = 0.1  # jittered GT: centre moved by up to this fraction of each size, log sizes by up to it


def jitter_boxes(key, boxes, copies: int, max_yaw_deg: float):
    """``copies`` randomly perturbed copies of each box: (B, M, 7) voxels -> (B, M * copies, 7),
    copy-major (rows ``[c M, (c + 1) M)`` are copy c). Each copy's centre moves along the world
    axes by ``U(-0.1, 0.1)`` times its (w, l, h), its log sizes by ``U(-0.1, 0.1)`` and its yaw
    by ``U(-max_yaw_deg, max_yaw_deg)`` degrees (then wrapped to [-pi/2, pi/2))."""
    boxes = jnp.asarray(boxes, jnp.float32)
    b, m = boxes.shape[:2]
    k_shift, k_size, k_yaw = jax.random.split(key, 3)
    tiled = jnp.tile(boxes, (1, copies, 1))
    shape = (b, m * copies, 3)
    shift = jax.random.uniform(k_shift, shape, minval=-JITTER_FRACTION, maxval=JITTER_FRACTION)
    log_size = jax.random.uniform(k_size, shape, minval=-JITTER_FRACTION, maxval=JITTER_FRACTION)
    yaw = jnp.deg2rad(max_yaw_deg) * jax.random.uniform(k_yaw, (b, m * copies), minval=-1.0, maxval=1.0)
    sizes = tiled[..., 3:6]
    return jnp.concatenate([tiled[..., :3] + shift * sizes, sizes * jnp.exp(log_size),
                            wrap_angle(tiled[..., 6] + yaw)[..., None]], axis=-1)


def match_rois(rois, roi_valid, gt_boxes, gt_mask, fg_iou: float = PAPER_FG_IOU,
               bg_iou: float | None = None):
    """Labels the RoIs of one scene.

    Args:
      rois: (N, 7) boxes, voxels. roi_valid: (N,) bool.
      gt_boxes: (M, 7) voxels, M >= 1 (see `anchor_targets.ensure_gt_rows`). gt_mask: (M,) bool.
      fg_iou: foreground threshold (IoU >= fg_iou). bg_iou: background below it (None: fg_iou).

    Returns:
      labels: (N,) int32 `POSITIVE` / `NEGATIVE` / `IGNORE`.
      matched: (N,) int32 index of the best valid GT (0 when there is none).
      max_iou: (N,) float32 its IoU (-1 for invalid RoIs or no valid GT).
    """
    bg_iou = fg_iou if bg_iou is None else bg_iou
    if not 0 <= bg_iou <= fg_iou <= 1:
        raise ValueError(f"match_rois: need 0 <= bg_iou <= fg_iou <= 1, found {bg_iou}, {fg_iou}")
    roi_valid = jnp.asarray(roi_valid, bool)
    iou = rotated_iou_3d(rois, gt_boxes)  # (N, M)
    iou = jnp.where(roi_valid[:, None] & jnp.asarray(gt_mask, bool)[None, :], iou, -1.0)
    max_iou = jnp.max(iou, axis=1)
    matched = jnp.argmax(iou, axis=1).astype(jnp.int32)
    labels = jnp.where(max_iou >= fg_iou, POSITIVE, jnp.where(max_iou < bg_iou, NEGATIVE, IGNORE))
    labels = jnp.where(roi_valid, labels, IGNORE).astype(jnp.int32)
    return labels, matched, max_iou


def rcnn_targets(key, rois, roi_valid, gt_boxes, gt_mask, gt_labels=None, has_labels=None, *,
                 fg_iou: float = PAPER_FG_IOU, bg_iou: float | None = None,
                 num_samples: int = 256, positive_fraction: float = 0.5, append_gt: bool = True,
                 jitter_gt: int = 0, jitter_yaw_deg: float = 45.0):
    """Matching + sampling + targets for a batch (module doc).

    Args:
      key: `jax.random` key, split over the batch (same key, same sample).
      rois: (B, N, 7) proposals, voxels. roi_valid: (B, N) bool.
      gt_boxes: (B, M, 7) voxels. gt_mask: (B, M) bool.
      gt_labels: optional (B, M) int, 1..K known categories, < 1 unknown.
      has_labels: optional (B,) bool, whether background RoIs get the category target 0.
      jitter_gt, jitter_yaw_deg: jittered GT copies appended as RoIs (module doc; 0: none).

    Returns:
      dict of (B, S) arrays, S = ``num_samples``: ``indices`` int32 into the N' = N (+ M (1 + J)) RoI
      rows; ``rois`` (B, S, 7) the sampled RoIs; ``valid`` bool; ``is_foreground`` bool;
      ``deltas`` (B, S, 7) `roi_coder` targets (0 off the foreground); ``matched_boxes``
      (B, S, 7) the matched GT (the RoI itself off the foreground); ``iou`` float32 best IoU;
      ``categories`` int32 (0 background); ``category_valid`` bool.
    """
    rois = jnp.asarray(rois, jnp.float32)
    roi_valid = jnp.asarray(roi_valid, bool)
    gt_boxes, gt_mask = ensure_gt_rows(jnp.asarray(gt_boxes, jnp.float32), jnp.asarray(gt_mask, bool))
    if rois.ndim != 3 or rois.shape[-1] != 7 or roi_valid.shape != rois.shape[:2]:
        raise ValueError(f"rcnn_targets: expected rois (B, N, 7) and roi_valid (B, N), found "
                         f"{tuple(rois.shape)} and {tuple(roi_valid.shape)}")
    if gt_labels is None:
        gt_labels = jnp.full(gt_mask.shape, -1, jnp.int32)
    else:
        gt_labels = jnp.asarray(gt_labels, jnp.int32)
        if gt_labels.shape[-1] == 0:
            gt_labels = jnp.full(gt_mask.shape, -1, jnp.int32)
    if gt_labels.shape != gt_mask.shape:
        raise ValueError(f"rcnn_targets: gt_labels shape {tuple(gt_labels.shape)} does not match "
                         f"gt_mask {tuple(gt_mask.shape)}")
    if has_labels is None:
        has_labels = jnp.any(gt_mask & (gt_labels >= 1), axis=1)
    has_labels = jnp.asarray(has_labels, bool)
    if append_gt:
        rois = jnp.concatenate([rois, gt_boxes], axis=1)
        roi_valid = jnp.concatenate([roi_valid, gt_mask], axis=1)
    if jitter_gt > 0:
        key, jitter_key = jax.random.split(key)
        rois = jnp.concatenate([rois, jitter_boxes(jitter_key, gt_boxes, jitter_gt, jitter_yaw_deg)], axis=1)
        roi_valid = jnp.concatenate([roi_valid, jnp.tile(gt_mask, (1, jitter_gt))], axis=1)

    def one(k, boxes, valid, gt, mask, labels_gt, labelled):
        labels, matched, max_iou = match_rois(boxes, valid, gt, mask, fg_iou, bg_iou)
        idx, fg, ok = sample_anchors(k, labels, num_samples, positive_fraction)
        fg = fg & ok
        sampled = boxes[idx]
        target = jnp.where(fg[:, None], gt[matched[idx]], sampled)
        safe_roi = jnp.where(fg[:, None], sampled, _UNIT_BOX)
        deltas = jnp.where(fg[:, None], roi_coder.encode(target, safe_roi), 0.0)
        label = labels_gt[matched[idx]]
        categories = jnp.where(fg, jnp.maximum(label, 0), BACKGROUND)
        category_valid = ok & jnp.where(fg, label >= 1, labelled)
        return {
            "indices": idx,
            "rois": sampled,
            "valid": ok,
            "is_foreground": fg,
            "deltas": deltas,
            "matched_boxes": target,
            "iou": max_iou[idx],
            "categories": categories.astype(jnp.int32),
            "category_valid": category_valid,
        }

    keys = jax.random.split(key, rois.shape[0])
    return jax.vmap(one)(keys, rois, roi_valid, gt_boxes, gt_mask, gt_labels, has_labels)
