"""The 3D midpoint-offset box representation (paper eq. 2, after Oriented R-CNN) and its coder.

A yawed box is described by its axis-aligned hull and two offsets that place the hull-touching
vertices of its BEV rectangle on the hull's top and right edges:

* hull: ``(xmin, ymin, zmin, xmax, ymax, zmax)`` = `convention.axis_aligned_hull`, size
  ``(W, L, H)`` = ``(|w cos| + |l sin|, |w sin| + |l cos|, h)``, centre ``(c_x, c_y, c_z)``.
* ``alpha = (v_x - c_x) / W`` with ``v`` the BEV vertex on the hull's top edge (max y);
* ``beta = (u_y - c_y) / L`` with ``u`` the BEV vertex on the hull's right edge (max x).

Both offsets lie in ``[-0.5, 0.5]``. This is the "hull-centre normalised" form used by the
authors' code for both heads; it is unit free, so the anchor coder and the FCOS targets share
it (the paper's eq. 5 writes the FCOS offsets relative to the voxel position instead).

Vertex choice (the deterministic near-axis-aligned rule). When an edge of the box is exactly
horizontal two corners tie for "top". We never search corners; with ``theta`` wrapped to
``[-pi/2, pi/2)`` the pair is read off the parameters:

* ``theta >= 0``: top = ``c + (w/2) u + (l/2) v``, right = ``c + (w/2) u - (l/2) v``;
* ``theta < 0``:  top = ``c - (w/2) u + (l/2) v``, right = ``c + (w/2) u + (l/2) v``,

with ``u = (cos, sin)`` the box's w axis and ``v = (-sin, cos)`` its l axis. The two vertices
are always adjacent corners, so decoding never degenerates. An axis-aligned box (theta 0 or
-pi/2) always encodes to ``(alpha, beta) = (0.5, -0.5)``. Boxes within ``snap_tol`` radians of
axis-aligned are encoded as exactly axis-aligned, so that float noise in a ground-truth yaw
(e.g. ``1.5707964`` for pi/2) cannot flip the targets to ``(-0.5, 0.5)``; the encoded box then
differs from the input by at most that rotation.

Decoding (`midpoint_to_boxes`): clamp the offsets to ``[-0.5, 0.5]``, place
``v0 = (c_x + alpha W, ymax)`` and ``v1 = (xmax, c_y + beta L)``; together with their
reflections through the centre they form a parallelogram, made a rectangle by scaling both
centre-to-vertex vectors to the longer one. Then ``l = |v0 - v1|``, ``w = 2 |m - c|`` and
``theta = atan2(m - c)`` wrapped to ``[-pi/2, pi/2)``, with ``m`` the midpoint of ``v0 v1``.

The anchor coder (`encode_deltas` / `decode_deltas`) expresses the hull relative to an
axis-aligned anchor: ``(dx, dy, dz) = (c - c_a) / size_a``, ``(dw, dl, dh) = log(size / size_a)``,
then ``(alpha, beta)``. Units: voxels (any consistent frame). Every function takes any leading
batch shape and is jit/vmap/grad-able with finite gradients.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from nerfrpn_jax.boxes import convention as cv

# Decode clamp of the log size ratios: |log(16 / 1000)| (torchvision's bbox_xform_clip).
LOG_RATIO_CLIP = math.log(1000.0 / 16.0)
# Yaw tolerance (radians) under which a box is encoded as exactly axis-aligned.
DEFAULT_SNAP_TOL = 1e-4
NUM_DELTAS = 8  # (dx, dy, dz, dw, dl, dh, d_alpha, d_beta)

_EPS = 1e-12


def _safe_div(num, den):
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _safe_norm(x, y):
    """sqrt(x^2 + y^2) with a finite gradient at 0."""
    n2 = x * x + y * y
    ok = n2 > _EPS
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def snap_yaw(theta, snap_tol: float = DEFAULT_SNAP_TOL):
    """Wraps yaw to [-pi/2, pi/2) and snaps it to 0 or -pi/2 within `snap_tol` radians."""
    theta = cv.wrap_angle(theta)
    near_zero = jnp.abs(theta) < snap_tol
    near_half = (theta + math.pi / 2 < snap_tol) | (math.pi / 2 - theta < snap_tol)
    return jnp.where(near_zero, 0.0, jnp.where(near_half, -math.pi / 2, theta))


def boxes_to_midpoint(boxes, snap_tol: float = DEFAULT_SNAP_TOL):
    """Encodes yawed boxes into (hull, offsets).

    Args:
      boxes: (..., 7) boxes (x, y, z, w, l, h, theta), voxels.
      snap_tol: yaw tolerance (radians) for the axis-aligned snap (see module doc); 0 disables.

    Returns:
      hull: (..., 6) axis-aligned hull (xmin, ymin, zmin, xmax, ymax, zmax) of the (snapped) box.
      offsets: (..., 2) (alpha, beta) in [-0.5, 0.5]; 0 for a box with a zero-size hull.
    """
    boxes = jnp.asarray(boxes)
    theta = snap_yaw(boxes[..., cv.THETA], snap_tol)
    boxes = jnp.concatenate([boxes[..., : cv.THETA], theta[..., None]], axis=-1)
    c, s = jnp.cos(theta), jnp.sin(theta)
    half_w, half_l = 0.5 * boxes[..., cv.W], 0.5 * boxes[..., cv.L]
    sign = jnp.where(theta >= 0, 1.0, -1.0)
    top_x = sign * half_w * c - half_l * s
    right_y = half_w * s - sign * half_l * c
    hull = cv.axis_aligned_hull(boxes)
    extent = hull[..., 3:5] - hull[..., 0:2]
    offsets = jnp.stack(
        [_safe_div(top_x, extent[..., 0]), _safe_div(right_y, extent[..., 1])], axis=-1
    )
    return hull, jnp.clip(offsets, -0.5, 0.5)


def midpoint_to_boxes(hull, offsets):
    """Decodes (hull, offsets) into rectangles; the inverse of `boxes_to_midpoint`.

    Args:
      hull: (..., 6) (xmin, ymin, zmin, xmax, ymax, zmax), voxels; max >= min.
      offsets: (..., 2) (alpha, beta); clamped to [-0.5, 0.5].

    Returns:
      (..., 7) boxes with theta in [-pi/2, pi/2). The same physical box as the encoded one,
      though possibly as ``(l, w, theta + pi/2)``.
    """
    hull, offsets = jnp.asarray(hull), jnp.asarray(offsets)
    centre = 0.5 * (hull[..., :3] + hull[..., 3:])
    size = hull[..., 3:] - hull[..., :3]
    alpha = jnp.clip(offsets[..., 0], -0.5, 0.5)
    beta = jnp.clip(offsets[..., 1], -0.5, 0.5)
    # Centre-relative BEV vertices on the top and right hull edges.
    v0x, v0y = alpha * size[..., 0], 0.5 * size[..., 1]
    v1x, v1y = 0.5 * size[..., 0], beta * size[..., 1]
    r0, r1 = _safe_norm(v0x, v0y), _safe_norm(v1x, v1y)
    radius = jnp.maximum(r0, r1)
    k0, k1 = _safe_div(radius, r0), _safe_div(radius, r1)
    v0x, v0y, v1x, v1y = v0x * k0, v0y * k0, v1x * k1, v1y * k1
    length = _safe_norm(v0x - v1x, v0y - v1y)
    mx, my = 0.5 * (v0x + v1x), 0.5 * (v0y + v1y)
    width = 2.0 * _safe_norm(mx, my)
    ok = mx * mx + my * my > _EPS
    theta = jnp.arctan2(jnp.where(ok, my, 0.0), jnp.where(ok, mx, 1.0))
    return jnp.stack(
        [
            centre[..., 0],
            centre[..., 1],
            centre[..., 2],
            width,
            length,
            size[..., 2],
            cv.wrap_angle(theta),
        ],
        axis=-1,
    )


def _centre_size(aabb):
    return 0.5 * (aabb[..., :3] + aabb[..., 3:]), aabb[..., 3:] - aabb[..., :3]


def encode_deltas(boxes, anchors, snap_tol: float = DEFAULT_SNAP_TOL):
    """Regression targets of yawed boxes relative to axis-aligned anchors (paper eq. 2).

    Args:
      boxes: (..., 7) ground-truth boxes, voxels.
      anchors: (..., 6) anchors (xmin, ymin, zmin, xmax, ymax, zmax), voxels, positive sizes.
      snap_tol: see `boxes_to_midpoint`.

    Returns:
      (..., 8) deltas (dx, dy, dz, dw, dl, dh, alpha, beta).
    """
    hull, offsets = boxes_to_midpoint(boxes, snap_tol)
    centre, size = _centre_size(hull)
    a_centre, a_size = _centre_size(jnp.asarray(anchors))
    d_centre = (centre - a_centre) / a_size
    d_size = jnp.log(jnp.maximum(size, _EPS) / a_size)
    return jnp.concatenate([d_centre, d_size, offsets], axis=-1)


def decode_deltas(deltas, anchors):
    """Boxes from deltas and anchors; the inverse of `encode_deltas`.

    Log size ratios are clamped from above at ``LOG_RATIO_CLIP`` (as torchvision) and the
    offsets to [-0.5, 0.5] before the parallelogram is rectified (module doc).

    Args:
      deltas: (..., 8) (dx, dy, dz, dw, dl, dh, alpha, beta).
      anchors: (..., 6) axis-aligned anchors, voxels.

    Returns:
      (..., 7) boxes, voxels, theta in [-pi/2, pi/2).
    """
    deltas = jnp.asarray(deltas)
    a_centre, a_size = _centre_size(jnp.asarray(anchors))
    centre = a_centre + deltas[..., 0:3] * a_size
    size = a_size * jnp.exp(jnp.minimum(deltas[..., 3:6], LOG_RATIO_CLIP))
    hull = jnp.concatenate([centre - 0.5 * size, centre + 0.5 * size], axis=-1)
    return midpoint_to_boxes(hull, deltas[..., 6:8])
