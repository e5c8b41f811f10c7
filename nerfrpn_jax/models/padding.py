"""The grid-size check of the backbones, and per-level validity masks of padded grids.

The backbones never change their strides with the input size: a grid whose spatial size is
not a multiple of the coarsest feature stride (32 for all three backbones) is refused
(`validate_grid`). Callers pad first (`nerfrpn_jax.data.batching.pad_batch` appends zero
voxels at the high end of each axis, so voxel coordinates of real voxels are unchanged, and
returns a mask of the real voxels); `downsample_mask` turns that mask into each level's
validity so the heads never propose boxes from padding.

Layout: grids ``(B, W, L, H, C)``, masks ``(B, W, L, H)`` bool, W/L/H in voxels.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp


def _ceil_to(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def validate_grid(x: jax.Array, coarsest_stride: int, name: str) -> None:
    """Raises ValueError unless ``x`` is ``(B, W, L, H, C)`` with W, L, H multiples of the stride.

    Args:
      x: the input grid (any array with a static shape; tracers are fine).
      coarsest_stride: the backbone's largest feature stride in voxels (e.g. 32).
      name: the caller, for the message.
    """
    if x.ndim != 5:
        raise ValueError(f"{name}: expected a grid (B, W, L, H, C), found shape {tuple(x.shape)}")
    spatial = tuple(x.shape[1:4])
    if any(n < coarsest_stride or n % coarsest_stride for n in spatial):
        padded = tuple(max(_ceil_to(n, coarsest_stride), coarsest_stride) for n in spatial)
        raise ValueError(
            f"{name}: grid (W, L, H) = {spatial} voxels must be a positive multiple of the "
            f"coarsest feature stride {coarsest_stride} in every axis (strides never change "
            f"with the input size); pad it first, e.g. with "
            f"nerfrpn_jax.data.batching.pad_batch(..., multiple={coarsest_stride}) -> {padded}")


def downsample_mask(mask: jax.Array, stride: int | Sequence[int]) -> jax.Array:
    """Validity of a feature level: a cell is valid if any input voxel it covers is valid.

    Args:
      mask: ``(B, W, L, H)`` bool validity of the input voxels.
      stride: the level's stride in voxels (int or 3 ints); cell ``i`` covers voxels
        ``[i * s, (i + 1) * s)`` on each axis (the last cell may be partial).

    Returns:
      ``(B, ceil(W / s), ceil(L / s), ceil(H / s))`` bool.
    """
    if mask.ndim != 4:
        raise ValueError(f"downsample_mask: expected mask (B, W, L, H), found {tuple(mask.shape)}")
    strides = (stride,) * 3 if isinstance(stride, int) else tuple(int(s) for s in stride)
    if len(strides) != 3 or any(s <= 0 for s in strides):
        raise ValueError(f"downsample_mask: stride must be a positive int or 3 of them, found {stride}")
    b = mask.shape[0]
    cells = [-(-n // s) for n, s in zip(mask.shape[1:], strides)]
    mask = jnp.pad(mask.astype(bool), [(0, 0)] + [(0, c * s - n) for c, s, n in
                                                   zip(cells, strides, mask.shape[1:])])
    shape = (b, cells[0], strides[0], cells[1], strides[1], cells[2], strides[2])
    return mask.reshape(shape).any(axis=(2, 4, 6))
