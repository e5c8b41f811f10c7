"""Scene editing as a function of the field: zero density inside chosen world boxes.

An edit is recorded in the field's static description, ``FieldConfig.removed_boxes``:
world boxes (x, y, z, w, l, h, theta) in metres (`nerfrpn_jax.boxes` convention: centre,
full sizes along the box axes, w along (cos theta, sin theta), yaw about +z
counter-clockwise), already enlarged by their margin. `nerfrpn_jax.nerf.field.geometry`
sets the density of every point inside any of them to zero, so every consumer of the field
(the renderer, the occupancy grid, the sampler, the one-graph detector of
`nerfrpn_jax.pipeline.graph`, the snapshot exporter's density grid) sees the edited scene
without a copy of a sampled grid and without retraining. Edits compose: removing more
boxes appends to the tuple; the parameters never change.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import BOX_DIM, validate_boxes


def inside_boxes(points, boxes) -> jnp.ndarray:
    """(..., 3) world points (metres) -> (...,) bool: inside any of ``boxes`` (B, 7) metres
    (faces included). ``boxes`` are static (numpy / tuples)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, BOX_DIM)
    inside = jnp.zeros(points.shape[:-1], bool)
    for x, y, z, w, l, h, theta in boxes:
        dx, dy, dz = points[..., 0] - x, points[..., 1] - y, points[..., 2] - z
        c, s = np.cos(theta), np.sin(theta)
        u, v = dx * c + dy * s, -dx * s + dy * c
        inside |= (jnp.abs(u) <= w / 2) & (jnp.abs(v) <= l / 2) & (jnp.abs(dz) <= h / 2)
    return inside


def enlarge(boxes_world, margin: float) -> np.ndarray:
    """(B, 7) boxes with every full size grown by ``2 * margin`` metres (centre and yaw kept)."""
    boxes = validate_boxes(np.asarray(boxes_world, np.float64).reshape(-1, BOX_DIM), "boxes_world").copy()
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"enlarge: margin must be finite and >= 0 metres, found {margin}")
    boxes[:, 3:6] += 2.0 * margin
    return boxes


def remove_boxes(field_config, boxes_world, margin: float = 0.0):
    """The field config whose density is zero inside ``boxes_world`` (B, 7) metres grown by
    ``margin`` metres on every side, on top of the edits it already has."""
    added = tuple(tuple(float(v) for v in b) for b in enlarge(boxes_world, margin))
    return dataclasses.replace(field_config, removed_boxes=tuple(field_config.removed_boxes) + added)
