"""Training targets of the anchor RPN: IoU matching and seeded balanced sampling.

Matching (paper Sec. 3.3, Faster R-CNN rules with 3D thresholds), on the axis-aligned IoU
between each anchor and each ground-truth box's axis-aligned hull:

* positive: best IoU >= ``pos_iou`` (0.35), or the anchor is one of a GT's best anchors
  (every anchor tying that GT's maximum IoU, when that maximum is > 0);
* negative: not positive and best IoU < ``neg_iou`` (0.2); ignored otherwise;
* anchors on padding voxels (``anchor_valid`` False) are always ignored and padded GT rows
  (``gt_mask`` False) never match anything.

Sampling: ``num_samples`` (256) anchors per scene, at most ``positive_fraction`` (0.5) of them
positive, the rest negative (fewer if a scene lacks them), uniformly at random from a
`jax.random` key; the output has the fixed size ``num_samples`` with a validity mask.

Everything is vectorised jnp over (anchors x GT), vmapped over the batch, jit-compatible.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import aligned_iou_3d, axis_aligned_hull
from nerfrpn_jax.models import box_coder

POSITIVE, NEGATIVE, IGNORE = 1, 0, -1


def ensure_gt_rows(gt_boxes, gt_mask):
    """(..., M, 7), (..., M) -> the same, with one masked-out zero row appended when M == 0
    (static shapes; reductions over GT then need no special case)."""
    if gt_boxes.shape[-2] > 0:
        return gt_boxes, gt_mask
    return (jnp.zeros(gt_boxes.shape[:-2] + (1, 7), gt_boxes.dtype),
            jnp.zeros(gt_mask.shape[:-1] + (1,), bool))


def match_anchors(anchors, anchor_valid, gt_boxes, gt_mask, pos_iou: float = 0.35,
                  neg_iou: float = 0.2):
    """Labels every anchor of one scene.

    Args:
      anchors: (N, 6) axis-aligned anchors (xmin, ymin, zmin, xmax, ymax, zmax), voxels.
      anchor_valid: (N,) bool, False for anchors on padding voxels.
      gt_boxes: (M, 7) yawed GT boxes, voxels. gt_mask: (M,) bool, False for padding rows.
      pos_iou, neg_iou: thresholds (module doc).

    Returns:
      labels: (N,) int32, `POSITIVE` / `NEGATIVE` / `IGNORE`.
      matched: (N,) int32 index of each anchor's highest-IoU valid GT (0 when there is none).
      max_iou: (N,) float32 that IoU (-1 when there is no valid GT or the anchor is invalid).
    """
    gt_boxes, gt_mask = ensure_gt_rows(jnp.asarray(gt_boxes, jnp.float32), jnp.asarray(gt_mask, bool))
    anchor_valid = jnp.asarray(anchor_valid, bool)
    iou = aligned_iou_3d(anchors, axis_aligned_hull(gt_boxes))  # (N, M)
    usable = anchor_valid[:, None] & gt_mask[None, :]
    iou = jnp.where(usable, iou, -1.0)
    max_iou = jnp.max(iou, axis=1)
    matched = jnp.argmax(iou, axis=1).astype(jnp.int32)
    labels = jnp.where(max_iou >= pos_iou, POSITIVE, jnp.where(max_iou < neg_iou, NEGATIVE, IGNORE))
    gt_best = jnp.max(iou, axis=0)  # (M,)
    is_best = jnp.any((iou == gt_best[None, :]) & (gt_best[None, :] > 0) & usable, axis=1)
    labels = jnp.where(is_best, POSITIVE, labels)
    labels = jnp.where(anchor_valid, labels, IGNORE).astype(jnp.int32)
    return labels, matched, max_iou


def sample_anchors(key, labels, num_samples: int = 256, positive_fraction: float = 0.5):
    """Draws a balanced random subset of labelled anchors of one scene.

    Args:
      key: a `jax.random` key (same key, same sample).
      labels: (N,) int32 from `match_anchors`.
      num_samples: static sample size S.
      positive_fraction: at most ``int(S * positive_fraction)`` positives.

    Returns:
      indices: (S,) int32 anchor indices, positives first.
      is_positive: (S,) bool.
      valid: (S,) bool, False for unused slots (too few labelled anchors).
    """
    if not 1 <= int(num_samples * positive_fraction) <= num_samples:
        raise ValueError(
            f"sample_anchors: need 1 <= num_samples * positive_fraction <= num_samples, found "
            f"num_samples={num_samples}, positive_fraction={positive_fraction}"
        )
    labels = jnp.asarray(labels)
    n = labels.shape[0]
    max_pos = min(int(num_samples * positive_fraction), n)
    max_neg = min(num_samples, n)
    key_pos, key_neg = jax.random.split(key)
    # Uniform random keys; non-candidates get 2 so they sort after every candidate.
    pos_key = jnp.where(labels == POSITIVE, jax.random.uniform(key_pos, (n,)), 2.0)
    neg_key = jnp.where(labels == NEGATIVE, jax.random.uniform(key_neg, (n,)), 2.0)
    _, pos_idx = jax.lax.top_k(-pos_key, max_pos)
    _, neg_idx = jax.lax.top_k(-neg_key, max_neg)
    num_pos = jnp.sum(labels[pos_idx] == POSITIVE)
    slot = jnp.arange(num_samples)
    from_pos = slot < num_pos
    neg_slot = jnp.clip(slot - num_pos, 0, max_neg - 1)
    indices = jnp.where(from_pos, pos_idx[jnp.minimum(slot, max_pos - 1)], neg_idx[neg_slot])
    valid = from_pos | ((slot - num_pos < max_neg) & (labels[neg_idx[neg_slot]] == NEGATIVE))
    return indices.astype(jnp.int32), from_pos, valid


def anchor_targets(key, anchors, anchor_valid, gt_boxes, gt_mask, *, pos_iou: float = 0.35,
                   neg_iou: float = 0.2, num_samples: int = 256, positive_fraction: float = 0.5,
                   snap_tol: float = box_coder.DEFAULT_SNAP_TOL):
    """Matching + sampling + regression targets for a batch.

    Args:
      key: `jax.random` key, split over the batch.
      anchors: (N, 6) anchors of all levels concatenated (`anchors.pyramid_anchors`), voxels.
      anchor_valid: (B, N) bool. gt_boxes: (B, M, 7) voxels. gt_mask: (B, M) bool.

    Returns:
      dict of (B, S) arrays: ``indices`` int32, ``is_positive`` bool, ``valid`` bool,
      ``deltas`` (B, S, 8) float32 regression targets (meaningful where positive),
      ``gt_boxes`` (B, S, 7) matched GT boxes (the anchor itself, as a box, where not positive).
    """
    gt_boxes, gt_mask = ensure_gt_rows(jnp.asarray(gt_boxes, jnp.float32), jnp.asarray(gt_mask, bool))

    def one(k, valid, boxes, mask):
        labels, matched, _ = match_anchors(anchors, valid, boxes, mask, pos_iou, neg_iou)
        idx, pos, ok = sample_anchors(k, labels, num_samples, positive_fraction)
        sampled_anchors = anchors[idx]
        anchor_boxes = jnp.concatenate(
            [0.5 * (sampled_anchors[:, :3] + sampled_anchors[:, 3:]),
             sampled_anchors[:, 3:] - sampled_anchors[:, :3], jnp.zeros((num_samples, 1))], axis=-1)
        target = jnp.where(pos[:, None], boxes[matched[idx]], anchor_boxes)
        return {
            "indices": idx,
            "is_positive": pos,
            "valid": ok,
            "deltas": box_coder.encode_deltas(target, sampled_anchors, snap_tol),
            "gt_boxes": target,
        }

    keys = jax.random.split(key, gt_boxes.shape[0])
    return jax.vmap(one)(keys, jnp.asarray(anchor_valid, bool), gt_boxes, gt_mask)
