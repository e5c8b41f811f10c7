"""Greedy non-maximum suppression on rotated 3D IoU, jit-compatible with static sizes.

Greedy NMS visits boxes by descending score (ties: lower index first) and keeps a box unless
an already kept box overlaps it with IoU > iou_threshold. Here the loop runs once per KEPT box
(a `lax.while_loop` that stops when no box is left or `max_output` are kept): the kept box
suppresses every remaining box it overlaps. An axis-aligned bound (A n B lies inside
hull(A) n hull(B), so IoU <= the hulls' overlap / union) finds the few boxes it could
suppress; only those get the exact rotated IoU. The result is exactly the textbook loop's;
tests check it against a float64 numpy implementation.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import convention as cv
from nerfrpn_jax.boxes.iou import _corner_offsets, _iou_from_offsets

DEFAULT_NEIGHBOURS = 32


def _iou_upper_bound(hull_a, vol_a, hull_b, vol_b):
    """Upper bound on rotated IoU from the axis-aligned hulls, broadcast over pairs."""
    lo = jnp.maximum(hull_a[..., :3], hull_b[..., :3])
    hi = jnp.minimum(hull_a[..., 3:], hull_b[..., 3:])
    inter = jnp.prod(jnp.maximum(hi - lo, 0.0), axis=-1)
    inter = jnp.minimum(inter, jnp.minimum(vol_a, vol_b))
    union = vol_a + vol_b - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def _greedy_keep(boxes, offsets, hull, vol, groups, alive, iou_threshold, max_output, neighbours,
                 track_owner: bool = False):
    """Greedy loop: each kept box suppresses the remaining boxes it overlaps.

    Per kept box, the axis-aligned bound finds the boxes it could suppress; when there are at
    most `neighbours` of them only those get the exact IoU, otherwise the whole row does.
    Returns keep (n,) bool and, with ``track_owner`` (static), owner (n,) int32: the rank among
    the kept boxes of the box that kept or suppressed each box (-1: neither).
    """
    n = boxes.shape[0]
    index = jnp.arange(n)

    def exact(i, cols):
        off_i = tuple(o[:, i] for o in offsets)
        off_c = tuple(o[:, cols] for o in offsets)
        return _iou_from_offsets(boxes[i], boxes[cols], off_i, off_c) > iou_threshold

    def cond(state):
        removed, _, kept = state[:3]
        return jnp.any(alive & ~removed) & (kept < max_output)

    def body(state):
        before, keep, kept = state[:3]
        i = jnp.argmax(alive & ~before)  # the highest-scoring remaining box
        candidate = (
            (_iou_upper_bound(hull[i], vol[i], hull, vol) > iou_threshold)
            & (index > i)
            & (groups == groups[i])
            & ~before
        )
        if neighbours > 0:
            flag, cols = jax.lax.top_k(candidate.astype(jnp.float32), neighbours)
            removed = jax.lax.cond(
                jnp.sum(candidate) <= neighbours,
                lambda r: r.at[cols].max((flag > 0) & exact(i, cols)),
                lambda r: r | (candidate & exact(i, index)),
                before,
            )
        else:
            removed = before | (candidate & exact(i, index))
        removed = removed.at[i].set(True)
        new_state = (removed, keep.at[i].set(True), kept + 1)
        if track_owner:
            new_state += (jnp.where(removed & ~before, kept, state[3]),)
        return new_state

    init = (jnp.zeros(n, bool), jnp.zeros(n, bool), jnp.int32(0))
    if track_owner:
        init += (jnp.full(n, -1, jnp.int32),)
    final = jax.lax.while_loop(cond, body, init)
    return (final[1], final[3]) if track_owner else final[1]


@functools.partial(jax.jit, static_argnames=("max_output", "neighbours"))
def _nms(boxes, scores, groups, valid, iou_threshold, max_output, neighbours):
    order = jnp.argsort(-scores, stable=True)
    boxes, groups = boxes[order], groups[order]
    alive = (valid & (scores > -jnp.inf))[order]
    # Per-box quantities once, kept out of the per-pair fusions.
    offsets, hull, vol = jax.lax.optimization_barrier(
        (_corner_offsets(boxes), cv.axis_aligned_hull(boxes), cv.box_volume(boxes))
    )
    keep = _greedy_keep(
        boxes, offsets, hull, vol, groups, alive, iou_threshold, max_output, neighbours
    )
    (slots,) = jnp.nonzero(keep, size=max_output, fill_value=0)
    num_kept = jnp.minimum(jnp.sum(keep), max_output)
    is_valid = jnp.arange(max_output) < num_kept
    indices = jnp.where(is_valid, order[slots], 0).astype(jnp.int32)
    return indices, is_valid


def _check_inputs(boxes, scores, valid, group_ids):
    if not isinstance(boxes, jax.core.Tracer):
        boxes = cv.validate_boxes(boxes, "boxes")
    if jnp.ndim(boxes) != 2:
        raise ValueError(f"boxes: expected shape (N, 7), found {jnp.shape(boxes)}")
    n = jnp.shape(boxes)[0]
    for name, arr in (("scores", scores), ("valid", valid), ("group_ids", group_ids)):
        if arr is not None and jnp.shape(arr) != (n,):
            raise ValueError(f"{name}: expected shape ({n},) to match boxes, found {jnp.shape(arr)}")
    if not isinstance(scores, jax.core.Tracer):
        s = np.asarray(scores, np.float64)
        bad = np.isnan(s) | (s == np.inf)
        if bad.any():
            raise ValueError(f"scores: NaN or +inf at index {int(np.argmax(bad))}: {s[bad][0]}")
    return boxes


def batched_nms_3d(
    boxes,
    scores,
    group_ids,
    iou_threshold: float,
    max_output: int,
    *,
    valid=None,
    neighbours: int = DEFAULT_NEIGHBOURS,
):
    """Greedy rotated-3D NMS in which boxes of different groups never suppress each other.

    Used for per-level NMS (group = pyramid level). Arguments and results as `nms_3d`, plus
    group_ids: (N,) integers.
    """
    boxes = _check_inputs(boxes, scores, valid, group_ids)
    n = jnp.shape(boxes)[0]
    if n == 0:
        return jnp.zeros((max_output,), jnp.int32), jnp.zeros((max_output,), bool)
    valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
    return _nms(
        jnp.asarray(boxes, jnp.float32),
        jnp.asarray(scores, jnp.float32),
        jnp.asarray(group_ids, jnp.int32),
        valid,
        jnp.float32(iou_threshold),
        int(max_output),
        min(int(neighbours), n),
    )


def nms_3d(
    boxes,
    scores,
    iou_threshold: float,
    max_output: int,
    *,
    valid=None,
    neighbours: int = DEFAULT_NEIGHBOURS,
):
    """Greedy NMS on full rotated 3D IoU.

    Args:
      boxes: (N, 7) boxes (x, y, z, w, l, h, theta), any consistent units.
      scores: (N,) scores; -inf marks a box that is never kept.
      iou_threshold: a box is suppressed by a kept box when their IoU is > this.
      max_output: static number of output slots.
      valid: optional (N,) bool; False boxes are never kept and suppress nothing.
      neighbours: static number of bound-selected candidates that get the exact IoU per
        kept box (the whole row when more are possible; 0: always the whole row). Affects
        speed only, never the result.

    Returns:
      indices: (max_output,) int32 indices into `boxes` of the kept boxes, by descending
        score; 0 in unused slots.
      is_valid: (max_output,) bool, True for the used slots.

    Raises:
      ValueError: (concrete inputs) bad box shape/values, mismatched lengths, NaN or +inf
        scores.
    """
    n = jnp.shape(boxes)[0] if jnp.ndim(boxes) >= 1 else 0
    return batched_nms_3d(
        boxes, scores, jnp.zeros((n,), jnp.int32), iou_threshold, max_output,
        valid=valid, neighbours=neighbours,
    )
