"""Box deltas of the second stage in each RoI's own frame (paper eq. 7, after RoI Transformer).

For a RoI ``r = (x_r, y_r, z_r, w_r, l_r, h_r, theta_r)`` and a box ``b`` (both in voxels, the
`nerfrpn_jax.boxes` convention), with ``d = (x - x_r, y - y_r, z - z_r)``:

    g_x = ( d_x cos theta_r + d_y sin theta_r) / w_r      (offset along the RoI's w axis)
    g_y = (-d_x sin theta_r + d_y cos theta_r) / l_r      (offset along its l axis)
    g_z = d_z / h_r
    g_w = log(w / w_r),  g_l = log(l / l_r),  g_h = log(h / h_r)
    g_theta = (theta - theta_r) / (2 pi)

One box has several parameterisations: ``(w, l, theta + k pi)`` and ``(l, w, theta + pi/2 + k pi)``
for any integer k. The encoder picks the one whose yaw is nearest the RoI's: ``theta - theta_r``
is reduced modulo pi/2 to ``[-pi/4, pi/4)``, swapping ``w`` and ``l`` when an odd multiple of
pi/2 was removed, so ``g_theta`` lies in ``[-1/8, 1/8)`` and the target never jumps by a half
turn between equivalent forms (the reference subtracted raw yaws). `decode` inverts it with the
log sizes clamped from above at `box_coder.LOG_RATIO_CLIP` and theta wrapped to [-pi/2, pi/2).

Any leading batch shape; jit / vmap / grad-able.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from nerfrpn_jax.boxes import convention as cv
from nerfrpn_jax.models.box_coder import LOG_RATIO_CLIP

NUM_DELTAS = 7  # (g_x, g_y, g_z, g_w, g_l, g_h, g_theta)
_EPS = 1e-12


def encode(boxes, rois):
    """Deltas of ``boxes`` relative to ``rois``: (..., 7), (..., 7) -> (..., 7) (module doc).

    RoI sizes must be positive; box sizes are floored at 1e-12 before the log."""
    rois = jnp.asarray(rois)
    boxes = cv.nearest_parameterisation(boxes, rois[..., cv.THETA])
    c, s = jnp.cos(rois[..., cv.THETA]), jnp.sin(rois[..., cv.THETA])
    d = boxes[..., :3] - rois[..., :3]
    gx = (d[..., 0] * c + d[..., 1] * s) / rois[..., cv.W]
    gy = (-d[..., 0] * s + d[..., 1] * c) / rois[..., cv.L]
    gz = d[..., 2] / rois[..., cv.H]
    g_size = jnp.log(jnp.maximum(boxes[..., cv.W:cv.THETA], _EPS) / rois[..., cv.W:cv.THETA])
    g_theta = (boxes[..., cv.THETA] - rois[..., cv.THETA]) / (2 * math.pi)
    return jnp.concatenate([jnp.stack([gx, gy, gz], -1), g_size, g_theta[..., None]], axis=-1)


def decode(deltas, rois):
    """Boxes from deltas relative to ``rois``; the inverse of `encode`.

    Args:
      deltas: (..., 7). rois: (..., 7) voxels.

    Returns:
      (..., 7) boxes, voxels, theta wrapped to [-pi/2, pi/2).
    """
    deltas, rois = jnp.asarray(deltas), jnp.asarray(rois)
    c, s = jnp.cos(rois[..., cv.THETA]), jnp.sin(rois[..., cv.THETA])
    a = deltas[..., 0] * rois[..., cv.W]
    b = deltas[..., 1] * rois[..., cv.L]
    x = rois[..., cv.X] + a * c - b * s
    y = rois[..., cv.Y] + a * s + b * c
    z = rois[..., cv.Z] + deltas[..., 2] * rois[..., cv.H]
    size = rois[..., cv.W:cv.THETA] * jnp.exp(jnp.minimum(deltas[..., 3:6], LOG_RATIO_CLIP))
    theta = cv.wrap_angle(rois[..., cv.THETA] + 2 * math.pi * deltas[..., 6])
    return jnp.concatenate([jnp.stack([x, y, z], -1), size, theta[..., None]], axis=-1)
