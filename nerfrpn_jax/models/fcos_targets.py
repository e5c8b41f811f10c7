"""Training targets of the anchor-free (FCOS) RPN.

For every location of every level (`fcos_head.level_locations`, voxels) and every GT box:

* regression target: the 6 distances from the location to the faces of the GT's axis-aligned
  hull ``(x - xmin, y - ymin, z - zmin, xmax - x, ymax - y, zmax - z)`` divided by the level
  stride, and the GT's midpoint offsets ``(alpha, beta)`` (`box_coder.boxes_to_midpoint`,
  hull-centre normalised form; `fcos_head.decode_boxes` inverts it);
* the location is a candidate for the GT when it lies strictly inside the centre region, the
  cube of half-side ``center_radius * stride`` (1.5 strides) about the hull centre clipped to
  the hull (``center_radius = 0`` uses the whole hull), and the largest of its 6 distances
  (voxels) lies in the level's size range, inclusive at both ends (paper:
  [-1, 16], [16, 32], [32, 64], [64, inf]);
* a location with several candidate GTs takes the one with the smallest hull volume (the first
  in GT order on exact ties); locations on padding voxels and padded GT rows never match.

Centerness target: ``sqrt(prod over x, y, z of min(d0, d1) / max(d0, d1))`` of the assigned
distances (0 at non-positive locations).

Yaw from the axes: ``yaw_from_axis`` is the assigned GT's (snapped) yaw distance from the nearest
axis direction, radians in [0, pi/4] (0 at non-positive locations); the loss uses it to tell
rotated targets, whose offsets lie inside the offset range, from the near-axis ones at its
corners (`losses.fcos_loss`, ``offset_weight``).

Outputs are flattened over levels in order, each level in C order over (W_l, L_l, H_l), the
same order as `fcos_head.flatten_outputs` gives the head outputs.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import convention as cv
from nerfrpn_jax.models import box_coder
from nerfrpn_jax.models.anchor_targets import ensure_gt_rows
from nerfrpn_jax.models.fcos_head import level_locations

PAPER_SIZE_RANGES = ((-1.0, 16.0), (16.0, 32.0), (32.0, 64.0), (64.0, math.inf))


def pyramid_locations(level_shapes: Sequence[Sequence[int]], strides: Sequence[int],
                      size_ranges: Sequence[Sequence[float]] = PAPER_SIZE_RANGES):
    """Locations of all levels, flattened: (N, 3) voxels, (N,) stride, (N, 2) size range.

    Raises:
      ValueError: the numbers of level shapes, strides and size ranges differ.
    """
    if not (len(level_shapes) == len(strides) == len(size_ranges)):
        raise ValueError(
            f"pyramid_locations: {len(level_shapes)} level shapes, {len(strides)} strides and "
            f"{len(size_ranges)} size ranges; expected one of each per level"
        )
    locs, level_stride, level_range = [], [], []
    for shape, stride, rng in zip(level_shapes, strides, size_ranges):
        loc = level_locations(shape, stride).reshape(-1, 3)
        locs.append(loc)
        level_stride.append(jnp.full((loc.shape[0],), float(stride), jnp.float32))
        level_range.append(jnp.broadcast_to(jnp.asarray(rng, jnp.float32), (loc.shape[0], 2)))
    return jnp.concatenate(locs), jnp.concatenate(level_stride), jnp.concatenate(level_range)


def centerness_target(distances):
    """(..., 6) hull-face distances (any positive units) -> (...) centerness in [0, 1]."""
    lo = jnp.minimum(distances[..., :3], distances[..., 3:])
    hi = jnp.maximum(distances[..., :3], distances[..., 3:])
    ratio = jnp.where(hi > 0, jnp.maximum(lo, 0.0) / jnp.where(hi > 0, hi, 1.0), 0.0)
    return jnp.sqrt(jnp.prod(ratio, axis=-1))


def assign_locations(locations, strides, size_ranges, location_valid, gt_boxes, gt_mask,
                     center_radius: float = 1.5, snap_tol: float = box_coder.DEFAULT_SNAP_TOL):
    """FCOS targets of one scene.

    Args:
      locations: (N, 3) voxels; strides: (N,); size_ranges: (N, 2) voxels (`pyramid_locations`).
      location_valid: (N,) bool, False on padding voxels.
      gt_boxes: (M, 7) voxels; gt_mask: (M,) bool.
      center_radius: centre-sampling radius in strides (0: whole hull).
      snap_tol: see `box_coder.boxes_to_midpoint`.

    Returns:
      dict: ``labels`` (N,) bool positives; ``box`` (N, 8) regression targets (distances in
      strides, alpha, beta; zeros where not positive); ``centerness`` (N,); ``matched`` (N,)
      int32 assigned GT index (0 where not positive); ``yaw_from_axis`` (N,) radians in
      [0, pi/4], the assigned GT's yaw distance from the nearest axis (0 where not positive).
    """
    gt_boxes, gt_mask = ensure_gt_rows(jnp.asarray(gt_boxes, jnp.float32), jnp.asarray(gt_mask, bool))
    hull, offsets = box_coder.boxes_to_midpoint(gt_boxes, snap_tol)  # (M, 6), (M, 2)
    loc = locations[:, None, :]  # (N, 1, 3)
    dist = jnp.concatenate([loc - hull[None, :, :3], hull[None, :, 3:] - loc], axis=-1)  # (N, M, 6)
    if center_radius > 0:
        centre = 0.5 * (hull[:, :3] + hull[:, 3:])
        radius = center_radius * strides[:, None, None]  # (N, 1, 1)
        lo = jnp.maximum(centre[None] - radius, hull[None, :, :3])
        hi = jnp.minimum(centre[None] + radius, hull[None, :, 3:])
        inside = jnp.all((loc - lo > 0) & (hi - loc > 0), axis=-1)
    else:
        inside = jnp.min(dist, axis=-1) > 0
    max_dist = jnp.max(dist, axis=-1)
    in_range = (max_dist >= size_ranges[:, :1]) & (max_dist <= size_ranges[:, 1:])
    candidate = inside & in_range & gt_mask[None, :] & location_valid[:, None]
    volume = jnp.prod(hull[:, 3:] - hull[:, :3], axis=-1)
    cost = jnp.where(candidate, volume[None, :], jnp.inf)
    matched = jnp.argmin(cost, axis=1).astype(jnp.int32)
    labels = jnp.isfinite(jnp.min(cost, axis=1))
    assigned = jnp.take_along_axis(dist, matched[:, None, None], axis=1)[:, 0]  # (N, 6)
    box = jnp.concatenate([assigned / strides[:, None], offsets[matched]], axis=-1)
    box = jnp.where(labels[:, None], box, 0.0)
    yaw_from_axis = cv.yaw_from_axis(box_coder.snap_yaw(gt_boxes[:, 6], snap_tol))  # (M,)
    return {
        "labels": labels,
        "box": box,
        "centerness": jnp.where(labels, centerness_target(assigned), 0.0),
        "matched": jnp.where(labels, matched, 0),
        "yaw_from_axis": jnp.where(labels, yaw_from_axis[matched], 0.0),
    }


def fcos_targets(locations, strides, size_ranges, location_valid, gt_boxes, gt_mask, *,
                 center_radius: float = 1.5, snap_tol: float = box_coder.DEFAULT_SNAP_TOL):
    """`assign_locations` over a batch: location_valid (B, N), gt_boxes (B, M, 7), gt_mask (B, M)
    -> dict of (B, N, ...) arrays."""
    return jax.vmap(
        lambda valid, boxes, mask: assign_locations(
            locations, strides, size_ranges, valid, boxes, mask, center_radius, snap_tol)
    )(jnp.asarray(location_valid, bool), jnp.asarray(gt_boxes, jnp.float32), jnp.asarray(gt_mask, bool))
