"""Resampling a grid to the voxel scale a detector was trained at, and mapping boxes back.

A detector learns object sizes in voxels, so a grid whose longest side has R voxels is
resampled to the longest side R_train of the training grids (the checkpoint records it)
by one ISOTROPIC factor ``s = R_train / R`` (voxels keep their shape; a (160, 120, 80)
grid becomes (64, 48, 32) for R_train = 64). Output voxel ``j`` covers input voxels
``[j / s, (j + 1) / s)`` (the same lower face at voxel 0), so

* a point or box centre at ``x`` input voxels is at ``x * s`` resampled voxels;
* box sizes scale by ``s``; the yaw theta is unchanged (the scale is isotropic);
* each axis gets ``ceil(n * s)`` voxels, whose cover may reach past the input's upper face
  by less than one output voxel; the outside is empty (alpha and RGB zero), as for the
  zero padding the detector is trained with.

Values are interpolated with a triangle (trilinear) kernel widened by 1/s when
downsampling (``jax.image.scale_and_translate`` with antialias), so thin walls and legs
are averaged into the coarse voxels instead of being skipped by point sampling. Alpha
is interpolated as it is (it stays the opacity per voxel-sized step of the grid it came
from), as are the R, G, B channels.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import BOX_DIM
from nerfrpn_jax.boxes.convention import array_module

# Grids within this relative difference of the trained scale are used as they are.
DEFAULT_TOLERANCE = 0.05


@dataclasses.dataclass(frozen=True)
class Resampling:
    """How an input grid maps to the detector's voxel scale.

    Attributes:
      scale: s, resampled voxels per input voxel (1.0: no resampling).
      input_shape: (W, L, H) of the input grid.
      output_shape: (W', L', H') = ceil(input_shape * s) (input_shape when s == 1).
    """

    scale: float
    input_shape: tuple[int, int, int]
    output_shape: tuple[int, int, int]

    @property
    def identity(self) -> bool:
        return self.scale == 1.0

    @property
    def valid_size(self) -> np.ndarray:
        """(3,) float: the input grid's extent in resampled voxels, ``input_shape * s``."""
        return np.asarray(self.input_shape, np.float64) * self.scale

    def boxes_to_input(self, boxes):
        """(..., 7) boxes in resampled voxels -> (..., 7) boxes in input voxels: centres and
        sizes divided by s, theta unchanged; float32 numpy for host input, a jnp array of the
        input's dtype for jax arrays (inside a traced graph)."""
        scale = np.full(BOX_DIM, 1.0 / self.scale)
        scale[-1] = 1.0
        if array_module(boxes) is jnp:
            return boxes * jnp.asarray(scale, boxes.dtype)
        return (np.asarray(boxes, np.float64) * scale).astype(np.float32)


def plan_resampling(
    input_shape,
    trained_max_res: int | None,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    scale: float | None = None,
) -> Resampling:
    """Chooses the resampling of a grid for a detector trained at ``trained_max_res``.

    Args:
      input_shape: (W, L, H) voxels of the grid.
      trained_max_res: voxels along the longest side of the training grids (None: the
        detector has no scale, e.g. the threshold baseline; no resampling).
      tolerance: no resampling when ``|s - 1| <= tolerance``.
      scale: an explicit s (overrides ``trained_max_res``; 1.0 disables resampling).

    Raises:
      ValueError: a bad shape, scale or max-res.
    """
    shape = tuple(int(v) for v in np.asarray(input_shape).reshape(-1))
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"plan_resampling: input_shape must be 3 positive sizes, found {input_shape!r}")
    if scale is None:
        if trained_max_res is None:
            scale = 1.0
        else:
            if int(trained_max_res) < 1:
                raise ValueError(f"plan_resampling: trained_max_res must be >= 1, found {trained_max_res!r}")
            scale = int(trained_max_res) / max(shape)
            if abs(scale - 1.0) <= tolerance:
                scale = 1.0
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"plan_resampling: scale must be a positive number, found {scale!r}")
    if scale == 1.0:
        return Resampling(1.0, shape, shape)
    out = tuple(max(1, math.ceil(n * scale - 1e-6)) for n in shape)
    return Resampling(scale, shape, out)


def resample_grid(grid, plan: Resampling):
    """Resamples a (W, L, H, C) grid per ``plan`` (jit-compiled once per shape and plan;
    usable inside other jitted functions).

    Returns:
      (W', L', H', C) with ``(W', L', H') = plan.output_shape``, in the grid's float dtype
      (float32 for other dtypes; float64 stays float64, for finite-difference checks).
    """
    grid = jnp.asarray(grid)
    if not jnp.issubdtype(grid.dtype, jnp.floating):
        grid = grid.astype(jnp.float32)
    if grid.ndim != 4 or tuple(grid.shape[:3]) != plan.input_shape:
        raise ValueError(
            f"resample_grid: grid shape {grid.shape} does not match the plan's {plan.input_shape} + (C,)")
    if plan.identity:
        return grid
    return _resample(grid, plan)


@functools.partial(jax.jit, static_argnames="plan")
def _resample(grid, plan: Resampling):
    # Zeros around the grid, so that voxels past its faces blend with empty space.
    pad = int(math.ceil(1.0 / plan.scale)) + 2
    padded = jnp.pad(grid, ((pad, pad), (pad, pad), (pad, pad), (0, 0)))
    s = jnp.full((3,), plan.scale, grid.dtype)
    out = jax.image.scale_and_translate(
        padded, (*plan.output_shape, grid.shape[3]), (0, 1, 2), s, -pad * s,
        method="linear", antialias=True,
    )
    return out
