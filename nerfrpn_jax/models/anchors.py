"""Axis-aligned 3D anchors on the feature pyramid (anchor-based RPN).

Per level one base size (paper: 8/16/32/64 voxels at strides 4/8/16/32) times 13 aspect
ratios: (1,1,1), (1,1,2), (1,2,2), (1,1,3), (1,3,3) and all their distinct permutations.
An anchor's full side lengths along (x, y, z) are ``size * ratio`` (the authors' default,
not volume-normalised; ``normalize_volume=True`` divides by ``prod(ratio)^(1/3)``).

Layout. Anchors are axis-aligned boxes ``(xmin, ymin, zmin, xmax, ymax, zmax)`` in voxels of
the input grid. On a level of shape ``(W_l, L_l, H_l)`` and stride ``s`` the anchors of cell
``(i, j, k)`` are centred at ``((i, j, k) + center_offset) * s``; ``center_offset = 0.5`` (our
default) is the cell centre, the same convention as the FCOS locations, ``0.0`` reproduces
the reference (anchors on the cell corner). Flattened order is C order over
``(W_l, L_l, H_l, A)``: the anchor index is fastest, exactly the order of a head output of
shape ``(B, W_l, L_l, H_l, A)`` reshaped to ``(B, -1)``.
"""

from __future__ import annotations

import itertools
from typing import Sequence

import jax.numpy as jnp
import numpy as np

BASE_RATIOS = ((1, 1, 1), (1, 1, 2), (1, 2, 2), (1, 1, 3), (1, 3, 3))
PAPER_SIZES = (8.0, 16.0, 32.0, 64.0)
PAPER_STRIDES = (4, 8, 16, 32)


def anchor_ratios(base_ratios: Sequence[Sequence[float]] = BASE_RATIOS) -> np.ndarray:
    """All distinct permutations of each base ratio, base ratios in the given order and each
    one's permutations sorted. (R, 3) float; R = 13 for `BASE_RATIOS`."""
    out = []
    for ratio in base_ratios:
        if len(ratio) != 3 or min(ratio) <= 0:
            raise ValueError(f"anchor ratio: expected 3 positive numbers, found {ratio}")
        perms = sorted(set(itertools.permutations(float(r) for r in ratio)))
        out.extend(p for p in perms if p not in out)
    return np.asarray(out, np.float64)


def cell_anchor_sizes(size: float, ratios: np.ndarray, normalize_volume: bool = False) -> np.ndarray:
    """(A, 3) full anchor side lengths (voxels) of one level."""
    ratios = np.asarray(ratios, np.float64)
    if normalize_volume:
        ratios = ratios / np.cbrt(np.prod(ratios, axis=-1, keepdims=True))
    return float(size) * ratios


def level_anchors(
    level_shape: Sequence[int],
    stride: int,
    size: float,
    ratios: np.ndarray,
    center_offset: float = 0.5,
    normalize_volume: bool = False,
):
    """Anchors of one pyramid level.

    Args:
      level_shape: (W_l, L_l, H_l) cells of the level.
      stride: voxels of the input grid per cell.
      size: base anchor size, voxels.
      ratios: (A, 3) aspect ratios (`anchor_ratios`).
      center_offset: anchor centre within a cell, in cells (see module doc).
      normalize_volume: see `cell_anchor_sizes`.

    Returns:
      (W_l * L_l * H_l * A, 6) float32 jnp anchors (xmin, ymin, zmin, xmax, ymax, zmax), voxels.
    """
    half = jnp.asarray(0.5 * cell_anchor_sizes(size, ratios, normalize_volume), jnp.float32)
    axes = [(jnp.arange(n, dtype=jnp.float32) + center_offset) * stride for n in level_shape]
    centres = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 1, 3)
    return jnp.concatenate([centres - half, centres + half], axis=-1).reshape(-1, 6)


def pyramid_anchors(
    level_shapes: Sequence[Sequence[int]],
    strides: Sequence[int] = PAPER_STRIDES,
    sizes: Sequence[float] = PAPER_SIZES,
    base_ratios: Sequence[Sequence[float]] = BASE_RATIOS,
    center_offset: float = 0.5,
    normalize_volume: bool = False,
) -> list:
    """Anchors of every level: a list of (N_l * A, 6) arrays, one per level (see `level_anchors`).

    Raises:
      ValueError: the numbers of level shapes, strides and sizes differ.
    """
    if not (len(level_shapes) == len(strides) == len(sizes)):
        raise ValueError(
            f"pyramid_anchors: {len(level_shapes)} level shapes, {len(strides)} strides and "
            f"{len(sizes)} sizes; expected one of each per level"
        )
    ratios = anchor_ratios(base_ratios)
    return [
        level_anchors(shape, stride, size, ratios, center_offset, normalize_volume)
        for shape, stride, size in zip(level_shapes, strides, sizes)
    ]
