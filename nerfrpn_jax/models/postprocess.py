"""From raw head outputs to a fixed number of scored oriented proposals per scene.

Both heads (paper Sec. 3.3 and the released inference code), per scene:

1. padding voxels are excluded (their scores are -inf before top-k);
2. per level, the top ``pre_nms_top_k`` (2500) candidates by score: anchors by objectness
   logit, FCOS locations by ``sigmoid(cls) * sigmoid(centerness)``;
3. decoding (`box_coder.decode_deltas` / `fcos_head.decode_boxes`) and the final score:
   ``sigmoid(logit)`` for anchors, ``sqrt(sigmoid(cls) * sigmoid(ctr))`` for FCOS;
4. candidates are dropped (boxes AND scores together, through one validity mask; the
   reference filtered the boxes but not their scores) when the box centre lies outside the
   scene ``[0, size]`` (voxels, per axis, the unpadded grid size), when any side is below
   ``min_size`` (1e-3 voxels), or when the score is <= ``score_threshold`` (default 0, off);
5. rotated 3D NMS at ``nms_iou`` (paper 0.1, released scripts 0.3): per level for the anchor
   head (`batched_nms_3d`, level = group), one NMS across levels for FCOS (`nms_3d`);
6. the ``post_nms_top_k`` (2500) best survivors, by descending score, with a validity mask.

Shapes are static (jit-compiled once per input shape); scenes are processed one after the
other with `lax.map` so each NMS keeps its data-dependent fast path.

Returns dicts of ``boxes`` (B, K, 7) voxels, ``scores`` (B, K) in [0, 1], ``valid`` (B, K)
bool and ``levels`` (B, K) int32, K = ``post_nms_top_k``; invalid slots hold zeros.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import batched_nms_3d, nms_3d
from nerfrpn_jax.models import box_coder, fcos_head

PAPER_NMS_IOU = 0.1
RELEASED_NMS_IOU = 0.3


def _level_slices(level_sizes: Sequence[int]):
    start = 0
    for size in level_sizes:
        yield start, start + int(size)
        start += int(size)


def _keep_mask(boxes, scores, ok, scene_size, min_size, score_threshold):
    centre = boxes[:, :3]
    inside = jnp.all((centre >= 0) & (centre <= scene_size[None, :]), axis=-1)
    big = jnp.all(boxes[:, 3:6] >= min_size, axis=-1)
    return ok & inside & big & (scores > score_threshold)


def _finish(boxes, scores, levels, keep, idx, valid):
    valid = valid & keep[idx]
    return {
        "boxes": jnp.where(valid[:, None], boxes[idx], 0.0),
        "scores": jnp.where(valid, scores[idx], 0.0),
        "valid": valid,
        "levels": jnp.where(valid, levels[idx], 0),
    }


def anchor_proposals(logits, deltas, anchors, anchor_valid, scene_sizes, level_sizes, *,
                     pre_nms_top_k: int = 2500, post_nms_top_k: int = 2500,
                     nms_iou: float = PAPER_NMS_IOU, min_size: float = 1e-3,
                     score_threshold: float = 0.0):
    """Anchor-RPN proposals.

    Args:
      logits: (B, N) objectness logits; deltas: (B, N, 8) (`anchor_head.flatten_outputs`).
      anchors: (N, 6) voxels (`anchors.pyramid_anchors`, concatenated).
      anchor_valid: (B, N) bool. scene_sizes: (B, 3) unpadded (W, L, H), voxels.
      level_sizes: static anchors per level (sums to N).

    Returns:
      See the module doc.
    """
    level_sizes = tuple(int(n) for n in level_sizes)
    if sum(level_sizes) != logits.shape[1]:
        raise ValueError(f"anchor_proposals: level_sizes {level_sizes} do not sum to N={logits.shape[1]}")

    def one(args):
        lg, dl, valid, size = args
        lg = jnp.where(valid, lg, -jnp.inf)
        boxes, scores, ok, levels = [], [], [], []
        for level, (lo, hi) in enumerate(_level_slices(level_sizes)):
            top, idx = jax.lax.top_k(lg[lo:hi], min(pre_nms_top_k, hi - lo))
            boxes.append(box_coder.decode_deltas(dl[lo:hi][idx], anchors[lo:hi][idx]))
            scores.append(jax.nn.sigmoid(top))
            ok.append(jnp.isfinite(top))
            levels.append(jnp.full(idx.shape, level, jnp.int32))
        boxes, scores, ok, levels = (jnp.concatenate(x) for x in (boxes, scores, ok, levels))
        keep = _keep_mask(boxes, scores, ok, size, min_size, score_threshold)
        idx, valid_out = batched_nms_3d(boxes, jnp.where(keep, scores, -jnp.inf), levels, nms_iou,
                                        post_nms_top_k, valid=keep)
        return _finish(boxes, scores, levels, keep, idx, valid_out)

    return jax.lax.map(one, (logits, deltas, jnp.asarray(anchor_valid, bool),
                             jnp.asarray(scene_sizes, jnp.float32)))


def fcos_proposals(cls_logits, box, centerness_logits, locations, strides, location_valid,
                   scene_sizes, level_sizes, *, pre_nms_top_k: int = 2500,
                   post_nms_top_k: int = 2500, nms_iou: float = PAPER_NMS_IOU,
                   min_size: float = 1e-3, score_threshold: float = 0.0):
    """FCOS-RPN proposals.

    Args:
      cls_logits, centerness_logits: (B, N); box: (B, N, 8) (`fcos_head.flatten_outputs`).
      locations: (N, 3) voxels; strides: (N,) (`fcos_targets.pyramid_locations`).
      location_valid: (B, N) bool. scene_sizes: (B, 3) unpadded (W, L, H), voxels.
      level_sizes: static locations per level (sums to N).

    Returns:
      See the module doc.
    """
    level_sizes = tuple(int(n) for n in level_sizes)
    if sum(level_sizes) != cls_logits.shape[1]:
        raise ValueError(f"fcos_proposals: level_sizes {level_sizes} do not sum to N={cls_logits.shape[1]}")

    def one(args):
        cl, bx, ct, valid, size = args
        pre = jnp.where(valid, jax.nn.sigmoid(cl) * jax.nn.sigmoid(ct), -jnp.inf)
        boxes, scores, ok, levels = [], [], [], []
        for level, (lo, hi) in enumerate(_level_slices(level_sizes)):
            top, idx = jax.lax.top_k(pre[lo:hi], min(pre_nms_top_k, hi - lo))
            boxes.append(fcos_head.decode_boxes(bx[lo:hi][idx], locations[lo:hi][idx],
                                                strides[lo:hi][idx]))
            scores.append(jnp.sqrt(jnp.maximum(top, 0.0)))
            ok.append(jnp.isfinite(top))
            levels.append(jnp.full(idx.shape, level, jnp.int32))
        boxes, scores, ok, levels = (jnp.concatenate(x) for x in (boxes, scores, ok, levels))
        keep = _keep_mask(boxes, scores, ok, size, min_size, score_threshold)
        idx, valid_out = nms_3d(boxes, jnp.where(keep, scores, -jnp.inf), nms_iou, post_nms_top_k,
                                valid=keep)
        return _finish(boxes, scores, levels, keep, idx, valid_out)

    return jax.lax.map(one, (cls_logits, box, centerness_logits, jnp.asarray(location_valid, bool),
                             jnp.asarray(scene_sizes, jnp.float32)))
