"""Weighted fusion of overlapping rotated 3D boxes (the detections of several views of a scene).

`fuse_boxes_3d` clusters boxes the way greedy NMS visits them (`nerfrpn_jax.boxes.nms`): by
descending score, each box not yet taken starts a cluster (its "keeper") and takes every
remaining box whose rotated IoU with it is > ``iou_threshold``. Where NMS keeps the keeper and
drops the rest, fusion replaces the cluster by one box:

* every member is written in the parameterisation nearest the keeper's yaw
  (`convention.nearest_parameterisation`: w / l swapped and theta moved by multiples of pi/2
  where needed), then centre, sizes and yaw are averaged with the members' scores as weights;
* its score is the members' mean score times ``min(count, num_views) / num_views``
  (weighted box fusion, Solovyev et al. 2021): a box that ``num_views`` views of the scene
  agree on keeps its score, one that a single view found loses in proportion.

The fused boxes come by descending fused score. Same units as the input, static shapes,
jit-compatible; tests check the clusters against a float64 numpy loop.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import convention as cv
from nerfrpn_jax.boxes.iou import _corner_offsets
from nerfrpn_jax.boxes.nms import DEFAULT_NEIGHBOURS, _check_inputs, _greedy_keep


@functools.partial(jax.jit, static_argnames=("max_output", "num_views", "neighbours"))
def _fuse(boxes, scores, valid, iou_threshold, max_output, num_views, neighbours):
    n = boxes.shape[0]
    order = jnp.argsort(-scores, stable=True)
    alive = (valid & (scores > -jnp.inf))[order]
    boxes, scores = boxes[order], scores[order]
    offsets, hull, vol = jax.lax.optimization_barrier(
        (_corner_offsets(boxes), cv.axis_aligned_hull(boxes), cv.box_volume(boxes)))
    keep, owner = _greedy_keep(boxes, offsets, hull, vol, jnp.zeros(n, jnp.int32), alive, iou_threshold,
                               max_output, neighbours, track_owner=True)
    member = alive & (owner >= 0)
    slot = jnp.where(member, owner, max_output)  # an extra slot collects the rest
    (keepers,) = jnp.nonzero(keep, size=max_output, fill_value=0)  # rank r -> sorted index
    aligned = cv.nearest_parameterisation(boxes, boxes[keepers[jnp.minimum(slot, max_output - 1)], cv.THETA])
    weight = jnp.where(member, jnp.maximum(scores, 0.0), 0.0)
    segments = functools.partial(jax.ops.segment_sum, segment_ids=slot, num_segments=max_output + 1)
    total = segments(weight)[:max_output]
    count = segments(member.astype(jnp.float32))[:max_output]
    mean_box = segments(aligned * weight[:, None])[:max_output] / jnp.maximum(total, 1e-12)[:, None]
    # Zero-score clusters fall back on the keeper itself.
    fused = jnp.where((total > 0)[:, None], mean_box, boxes[keepers])
    fused = fused.at[:, cv.THETA].set(cv.wrap_angle(fused[:, cv.THETA]))
    used = count > 0
    fused_scores = jnp.where(
        used, segments(jnp.where(member, scores, 0.0))[:max_output] / jnp.maximum(count, 1.0)
        * jnp.minimum(count, num_views) / num_views, -jnp.inf)
    rank = jnp.argsort(-fused_scores, stable=True)
    ok = used[rank]
    return {
        "boxes": jnp.where(ok[:, None], fused[rank], 0.0),
        "scores": jnp.where(ok, fused_scores[rank], 0.0),
        "valid": ok,
        "indices": jnp.where(ok, order[keepers[rank]], 0).astype(jnp.int32),
        "counts": jnp.where(ok, count[rank], 0.0).astype(jnp.int32),
    }


def fuse_boxes_3d(boxes, scores, iou_threshold: float, max_output: int, *, num_views: int = 1,
                  valid=None, neighbours: int = DEFAULT_NEIGHBOURS) -> dict:
    """Weighted fusion of overlapping boxes (module doc).

    Args:
      boxes: (N, 7) boxes (x, y, z, w, l, h, theta), any consistent units.
      scores: (N,) scores in [0, 1]; -inf marks a box that takes no part.
      iou_threshold: a box joins a cluster when its IoU with the keeper is > this.
      max_output: static number of output slots (clusters beyond it are dropped).
      num_views: static number of views the boxes came from (the score's denominator).
      valid: optional (N,) bool; False boxes take no part.
      neighbours: as `nms_3d` (speed only).

    Returns:
      dict of ``boxes`` (max_output, 7) fused boxes by descending fused score, ``scores``
      (max_output,), ``valid`` (max_output,) bool, ``indices`` (max_output,) int32: each
      cluster's keeper (its highest-scoring member) in the input, ``counts`` (max_output,)
      int32 members per cluster; unused slots hold 0.

    Raises:
      ValueError: (concrete inputs) as `nms_3d`, or num_views < 1.
    """
    if int(num_views) < 1:
        raise ValueError(f"num_views must be >= 1, found {num_views}")
    boxes = _check_inputs(boxes, scores, valid, None)
    n = jnp.shape(boxes)[0]
    if n == 0:
        return {"boxes": jnp.zeros((max_output, 7), jnp.float32), "scores": jnp.zeros((max_output,), jnp.float32),
                "valid": jnp.zeros((max_output,), bool), "indices": jnp.zeros((max_output,), jnp.int32),
                "counts": jnp.zeros((max_output,), jnp.int32)}
    valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
    return _fuse(jnp.asarray(boxes, jnp.float32), jnp.asarray(scores, jnp.float32), valid,
                 jnp.float32(iou_threshold), int(max_output), int(num_views), min(int(neighbours), n))
