"""Training-time augmentation of grids and their boxes (pure jnp, jit-able, seeded).

Grids are (W, L, H, C) over axes (x, y, z), z up, with the voxel convention of
`nerfrpn_jax.boxes.GridFrame`: voxel i covers [i, i + 1) in voxel coordinates, its centre is
at i + 0.5, and the grid spans [0, W] x [0, L] x [0, H]. Boxes are (G, 7) = (x, y, z, w, l,
h, theta) in those voxel coordinates, yaw CCW about +z (`nerfrpn_jax.boxes.convention`).
Rows where ``box_mask`` is False are padding and are returned unchanged.

Each transform moves the content by a map T and the boxes by the same T, so a box that
enclosed its object still does:

* `flip_x`: T(x, y, z) = (W - x, y, z). A direction at yaw t becomes yaw pi - t, the same
  box axis as -t, so theta -> -theta.
* `flip_y`: T(x, y, z) = (x, L - y, z), theta -> -theta.
* `rot90_z`: 90 degrees CCW seen from above, T(x, y, z) = (L - y, x, z); the grid becomes
  (L, W, H, C) (swap x/y, then flip the new x). A yaw-t box becomes a yaw-(t + pi/2) box,
  written without changing theta as (w, l) -> (l, w).
* `rotate_scale`: T(p) = s R(a) (p - m) + m about the grid centre m = (W, L, H) / 2, R(a) a
  CCW yaw by a, s an isotropic scale; the output voxel q takes the input value at T^-1(q)
  by trilinear interpolation with zeros outside. Boxes: centre -> T(centre), sizes * s,
  theta + a. Same output shape; content scaled up (s > 1) or rotated past the border is cut.

`augment_scene` draws each transform with its probability from one PRNG key, and wraps the
final theta of real boxes to [-pi/2, pi/2) (the same boxes, yaw has period pi). The rotation
angle is U(-max_angle, max_angle): the paper's +-10 degrees by default; ``max_angle = pi/4`` with
the flips and rot90 makes the yaw of every object uniform modulo 90 degrees (full-circle yaw
augmentation). Rotation about the grid centre cuts content that leaves the grid: for the synthetic
rooms padded square, +-45 degrees puts a corner of 27 % of the boxes and the centre of 12 % outside
(+-10 degrees: 9 % and 0.4 %); such boxes keep their full extent. rot90 changes
the shape unless W == L, and a jit-compiled branch must keep its shape, so `augment_scene`
applies rot90 only to grids with W == L and raises for W != L with p_rot90 > 0: pad batches
square (`nerfrpn_jax.data.batching.pad_batch(..., square_xy=True)`) or set p_rot90 = 0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import wrap_angle
from nerfrpn_jax.boxes.convention import H, L, THETA, W, X, Y, Z


def _keep_padding(new_boxes, boxes, box_mask):
    """Real rows from ``new_boxes``, padded rows (box_mask False) from ``boxes``."""
    return jnp.where(jnp.asarray(box_mask, bool)[..., None], new_boxes, boxes)


def flip_x(grid, boxes, box_mask):
    """Mirrors x: voxel i -> W - 1 - i, boxes x -> W - x, theta -> -theta.

    Shapes: grid (W, L, H, C), boxes (G, 7) voxels, box_mask (G,) -> (grid, boxes).
    """
    grid, boxes = jnp.asarray(grid), jnp.asarray(boxes)
    size = grid.shape[0]
    new = boxes.at[..., X].set(size - boxes[..., X]).at[..., THETA].set(-boxes[..., THETA])
    return grid[::-1], _keep_padding(new, boxes, box_mask)


def flip_y(grid, boxes, box_mask):
    """Mirrors y: voxel j -> L - 1 - j, boxes y -> L - y, theta -> -theta.

    Shapes: grid (W, L, H, C), boxes (G, 7) voxels, box_mask (G,) -> (grid, boxes).
    """
    grid, boxes = jnp.asarray(grid), jnp.asarray(boxes)
    size = grid.shape[1]
    new = boxes.at[..., Y].set(size - boxes[..., Y]).at[..., THETA].set(-boxes[..., THETA])
    return grid[:, ::-1], _keep_padding(new, boxes, box_mask)


def rot90_z(grid, boxes, box_mask):
    """Rotates 90 degrees CCW about +z: (x, y) -> (L - y, x), grid (W, L, H, C) -> (L, W, H, C).

    Boxes: (x, y, z, w, l, h, theta) -> (L - y, x, z, l, w, h, theta). Shapes: boxes (G, 7)
    voxels, box_mask (G,) -> (grid, boxes).
    """
    grid, boxes = jnp.asarray(grid), jnp.asarray(boxes)
    size_y = grid.shape[1]
    new = jnp.stack(
        [
            size_y - boxes[..., Y],
            boxes[..., X],
            boxes[..., Z],
            boxes[..., L],
            boxes[..., W],
            boxes[..., H],
            boxes[..., THETA],
        ],
        axis=-1,
    )
    return jnp.swapaxes(grid, 0, 1)[::-1], _keep_padding(new, boxes, box_mask)


def trilinear_resample(grid, source_points):
    """Samples ``grid`` at continuous voxel coordinates, zero outside.

    Args:
      grid: (W, L, H, C); voxel (i, j, k) holds the value at coordinate (i, j, k) + 0.5.
      source_points: (..., 3) voxel coordinates to sample.

    Returns:
      (..., C), the trilinear interpolation of the 8 surrounding voxel centres, where
      centres outside the grid count as zero (so values fade to 0 over the last half voxel).
    """
    grid = jnp.asarray(grid)
    size = jnp.asarray(grid.shape[:3], jnp.int32)
    u = jnp.asarray(source_points, grid.dtype) - 0.5
    base = jnp.floor(u)
    frac = u - base
    base = base.astype(jnp.int32)
    out = jnp.zeros(u.shape[:-1] + grid.shape[3:], grid.dtype)
    for corner in range(8):
        offset = jnp.asarray([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], jnp.int32)
        idx = base + offset
        valid = jnp.all((idx >= 0) & (idx < size), axis=-1)
        weight = jnp.prod(jnp.where(offset == 1, frac, 1.0 - frac), axis=-1)
        idx = jnp.clip(idx, 0, size - 1)
        value = grid[idx[..., 0], idx[..., 1], idx[..., 2]]
        out = out + jnp.where(valid, weight, 0.0)[..., None] * value
    return out


def rotate_scale(grid, boxes, box_mask, angle, scale):
    """Rotates by ``angle`` (radians, CCW about +z) and scales by ``scale`` about the centre.

    Content map T(p) = scale * R(angle) (p - m) + m with m = (W, L, H) / 2 voxels; the grid is
    resampled trilinearly (zero padding, same shape). Boxes: centre -> T(centre), sizes *
    scale, theta + angle. ``angle`` and ``scale`` may be traced scalars.

    Shapes: grid (W, L, H, C), boxes (G, 7) voxels, box_mask (G,) -> (grid, boxes).
    """
    grid, boxes = jnp.asarray(grid), jnp.asarray(boxes)
    dtype = grid.dtype
    angle = jnp.asarray(angle, dtype)
    scale = jnp.asarray(scale, dtype)
    mid = jnp.asarray(grid.shape[:3], dtype) / 2
    c, s = jnp.cos(angle), jnp.sin(angle)

    axes = [jnp.arange(n, dtype=dtype) + 0.5 for n in grid.shape[:3]]
    q = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1) - mid  # output centres, about m
    # T^-1(q) = R(-angle) (q - m) / scale + m.
    src = jnp.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1], q[..., 2]], -1)
    out = trilinear_resample(grid, src / scale + mid)

    d = boxes[..., :3].astype(dtype) - mid
    rotated = jnp.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
    centre = scale * rotated + mid
    new = jnp.concatenate(
        [centre, boxes[..., W:THETA] * scale, (boxes[..., THETA] + angle)[..., None]], axis=-1
    ).astype(boxes.dtype)
    return out.astype(dtype), _keep_padding(new, boxes, box_mask)


class Augmented(NamedTuple):
    """Output of `augment_scene`: grid (W, L, H, C), boxes (G, 7) voxels, box_mask (G,)
    (unchanged), and mask (W, L, H) bool or None when no mask was given."""

    grid: jax.Array
    boxes: jax.Array
    box_mask: jax.Array
    mask: jax.Array | None


def _check_probability(name: str, p: float) -> float:
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"augment_scene: {name} must lie in [0, 1], found {p}")
    return p


def augment_scene(
    key,
    grid,
    boxes,
    box_mask,
    *,
    mask=None,
    p_flip: float = 0.5,
    p_rot90: float = 0.5,
    p_rotate: float = 0.5,
    max_angle: float = math.pi / 18,
    scale_range: tuple[float, float] = (0.9, 1.1),
) -> Augmented:
    """Random flips of x and y, rot90 about z, then rotation + scale (jit-able).

    Each of flip x, flip y (each with ``p_flip``), rot90 (``p_rot90``) and rotate_scale
    (``p_rotate``, angle ~ U(-max_angle, max_angle) radians, scale ~ U(*scale_range)) is
    applied independently, in that order, drawn from ``key``. Probabilities and ranges are
    static Python numbers; a probability of 0 removes the transform from the graph.

    Args:
      key: a jax PRNG key.
      grid: (W, L, H, C) float grid, any channels (e.g. R, G, B, alpha).
      boxes: (G, 7) boxes in voxels; rows with box_mask False are returned unchanged.
      box_mask: (G,) bool.
      mask: optional (W, L, H) bool voxel validity (from `pad_batch`), transformed with the
        grid (resampled and thresholded at 0.5 by rotate_scale).

    Returns:
      `Augmented` (grid, boxes, box_mask, mask), same shapes; theta of real boxes wrapped to
      [-pi/2, pi/2).

    Raises:
      ValueError: a probability outside [0, 1], a bad scale range, a grid that is not rank
        4, or p_rot90 > 0 with W != L (see the module docstring).
    """
    grid, boxes = jnp.asarray(grid), jnp.asarray(boxes)
    box_mask = jnp.asarray(box_mask, bool)
    if grid.ndim != 4:
        raise ValueError(f"augment_scene: grid must be (W, L, H, C), found shape {grid.shape}")
    p_flip = _check_probability("p_flip", p_flip)
    p_rot90 = _check_probability("p_rot90", p_rot90)
    p_rotate = _check_probability("p_rotate", p_rotate)
    lo, hi = (float(v) for v in scale_range)
    if not 0.0 < lo <= hi:
        raise ValueError(f"augment_scene: scale_range must satisfy 0 < low <= high, found {scale_range}")
    if p_rot90 > 0 and grid.shape[0] != grid.shape[1]:
        raise ValueError(
            f"augment_scene: rot90 needs W == L under jit, found grid {grid.shape}; pad the batch "
            "square (pad_batch(..., square_xy=True)) or set p_rot90=0"
        )

    channels = grid.shape[-1]
    x = grid if mask is None else jnp.concatenate([grid, jnp.asarray(mask, grid.dtype)[..., None]], -1)

    def maybe(k, p, transform, x, boxes):
        if p == 0.0:
            return x, boxes
        return jax.lax.cond(jax.random.bernoulli(k, p), transform, lambda x, b: (x, b), x, boxes)

    k_fx, k_fy, k_rot90, k_rot, k_angle, k_scale = jax.random.split(key, 6)
    x, boxes = maybe(k_fx, p_flip, lambda x, b: flip_x(x, b, box_mask), x, boxes)
    x, boxes = maybe(k_fy, p_flip, lambda x, b: flip_y(x, b, box_mask), x, boxes)
    x, boxes = maybe(k_rot90, p_rot90, lambda x, b: rot90_z(x, b, box_mask), x, boxes)
    angle = jax.random.uniform(k_angle, (), minval=-max_angle, maxval=max_angle)
    scale = jax.random.uniform(k_scale, (), minval=lo, maxval=hi)
    x, boxes = maybe(k_rot, p_rotate, lambda x, b: rotate_scale(x, b, box_mask, angle, scale), x, boxes)

    boxes = _keep_padding(boxes.at[..., THETA].set(wrap_angle(boxes[..., THETA])), boxes, box_mask)
    out_mask = None if mask is None else x[..., channels] > 0.5
    return Augmented(x[..., :channels], boxes, box_mask, out_mask)


def augment_batch(key, grid, boxes, box_mask, *, mask=None, **kwargs) -> Augmented:
    """`augment_scene` on every scene of a batch, each with its own key from ``key``.

    Shapes: grid (B, W, L, H, C), boxes (B, G, 7) voxels, box_mask (B, G), mask (B, W, L, H)
    or None; keyword arguments as for `augment_scene`. Under vmap every branch is computed
    and selected, so the batch always pays for the resampling.
    """
    grid = jnp.asarray(grid)
    if grid.ndim != 5:
        raise ValueError(f"augment_batch: grid must be (B, W, L, H, C), found shape {grid.shape}")
    keys = jax.random.split(key, grid.shape[0])

    def one(k, g, b, bm, m):
        return augment_scene(k, g, b, bm, mask=m, **kwargs)

    return jax.vmap(one)(keys, grid, jnp.asarray(boxes), jnp.asarray(box_mask, bool), mask)
