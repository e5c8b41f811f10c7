"""Volume rendering with static shapes: occupancy-guided sample placement and compositing.

Every ray gets the same number of field evaluations ``n_samples`` (K), so the train step
has one shape. Placement along a ray inside the scene box ``[t_near, t_far]``:

1. ``n_candidates`` (C) equal bins split the ray; the bin centres are looked up in the
   occupancy grid (a gather, no network), giving ``n`` occupied bins.
2. If ``n <= K``, slot j takes the j-th occupied bin (slots j >= n are masked out) and a
   step of one bin. If ``n > K``, the occupied bins are subsampled evenly: slot j takes
   occupied bin ``floor((j + u) n / K)`` and stands for ``n / K`` bins of length. Either
   way the samples cover exactly the occupied length of the ray, in order.
3. The point is placed at a uniform random (training) or central (evaluation) offset
   inside its bin.

With a blank occupancy grid (all cells occupied) this is stratified sampling with K strata;
as the grid empties, samples concentrate where there is matter. `stratified_samples` is
the plain scheme without skipping (the benchmark's baseline).

Compositing: ``alpha_i = 1 - exp(-sigma_i dt_i)`` with ``dt`` in field units (world
metres times the frame's scale), ``T_i = exp(-sum_{j<i} sigma_j dt_j)``, weights
``w_i = T_i alpha_i`` (their sum, the opacity, is <= 1), colour ``sum w_i c_i + (1 - sum
w_i) * background``, depth ``sum w_i t_i`` (metres along the unit ray).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import occupancy


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Attributes:
      n_candidates: occupancy probes per ray (C).
      n_samples: field evaluations per ray (K).
      near: minimum distance from the ray origin, metres.
      skip_empty: place samples with the occupancy grid (`occupied_samples`); False gives
        plain stratified sampling (`stratified_samples`, n_candidates unused).
    """

    n_candidates: int = 256
    n_samples: int = 24
    near: float = 0.02
    skip_empty: bool = True


class Samples(NamedTuple):
    """Per-ray samples, all (R, K): t (metres along the unit ray), dt (metres), valid."""

    t: jax.Array
    dt: jax.Array
    valid: jax.Array


def ray_box(origins, directions, bbox_min, bbox_max, near: float):
    """Slab intersection of rays with a world box.

    Args:
      origins, directions: (R, 3) world metres / unit vectors.
      bbox_min, bbox_max: (3,) world box.
      near: lower bound on t.

    Returns:
      t_near, t_far (R,) metres; a ray that misses has t_far <= t_near.
    """
    inv = 1.0 / jnp.where(jnp.abs(directions) < 1e-9, 1e-9, directions)
    t0 = (bbox_min - origins) * inv
    t1 = (bbox_max - origins) * inv
    t_near = jnp.maximum(jnp.max(jnp.minimum(t0, t1), axis=-1), near)
    t_far = jnp.min(jnp.maximum(t0, t1), axis=-1)
    return t_near, t_far


def occupied_samples(
    key, grid: occupancy.OccupancyGrid, origins, directions, t_near, t_far, config: RenderConfig,
    randomized: bool = True,
) -> Samples:
    """K samples per ray in the occupied part of [t_near, t_far] (see the module docstring)."""
    c, k = config.n_candidates, config.n_samples
    r = origins.shape[0]
    length = jnp.maximum(t_far - t_near, 0.0)
    step = length / c  # (R,)
    centres = t_near[:, None] + (jnp.arange(c) + 0.5) * step[:, None]  # (R, C)
    points = origins[:, None, :] + centres[..., None] * directions[:, None, :]
    occ = occupancy.is_occupied(grid, points) & (length[:, None] > 0)  # (R, C)
    counts = jnp.cumsum(occ.astype(jnp.int32), axis=-1)  # inclusive rank + 1
    n = counts[:, -1]  # (R,)
    stride = jnp.maximum(n / k, 1.0)  # bins per slot
    if randomized:
        k_slot, k_bin = jax.random.split(key)
        u_slot = jax.random.uniform(k_slot, (r, k))
        u_bin = jax.random.uniform(k_bin, (r, k))
    else:
        u_slot = jnp.full((r, k), 0.5)
        u_bin = jnp.full((r, k), 0.5)
    slot = jnp.arange(k)[None, :]
    rank = jnp.where(n[:, None] > k, jnp.floor((slot + u_slot) * stride[:, None]), slot)
    rank = jnp.minimum(rank.astype(jnp.int32), jnp.maximum(n[:, None] - 1, 0))  # (R, K)
    # bin_of_rank[r, q] = index of the ray's q-th occupied bin (scatter, C per ray).
    rows = jnp.arange(r)[:, None]
    target = jnp.where(occ, counts - 1, c)  # non-occupied bins go out of range: dropped
    bin_of_rank = jnp.zeros((r, c), jnp.int32).at[rows, target].set(
        jnp.broadcast_to(jnp.arange(c, dtype=jnp.int32), (r, c)), mode="drop"
    )
    bin_index = jnp.take_along_axis(bin_of_rank, rank, axis=1)  # (R, K)
    t = t_near[:, None] + (bin_index + u_bin) * step[:, None]
    dt = stride[:, None] * step[:, None] * jnp.ones((1, k))
    valid = slot < n[:, None]
    return Samples(t, dt, valid)


def stratified_samples(key, t_near, t_far, n_samples: int, randomized: bool = True) -> Samples:
    """K stratified samples per ray over [t_near, t_far] (no skipping)."""
    r = t_near.shape[0]
    length = jnp.maximum(t_far - t_near, 0.0)
    step = length / n_samples
    u = jax.random.uniform(key, (r, n_samples)) if randomized else jnp.full((r, n_samples), 0.5)
    t = t_near[:, None] + (jnp.arange(n_samples) + u) * step[:, None]
    dt = jnp.broadcast_to(step[:, None], t.shape)
    valid = jnp.broadcast_to(length[:, None] > 0, t.shape)
    return Samples(t, dt, valid)


def compositing_weights(sigma, dt_field, valid):
    """(R, K) weights ``T_i alpha_i`` from densities and field-unit steps."""
    tau = jnp.where(valid, sigma * dt_field, 0.0)
    alpha = -jnp.expm1(-tau)
    transmittance = jnp.exp(-(jnp.cumsum(tau, axis=-1) - tau))
    return transmittance * alpha


def composite(weights, rgb, t, background):
    """Per-ray colour (R, 3), depth (R,) metres and opacity (R,) from (R, K) weights.

    ``background``: (3,) or (R, 3) colour behind the scene.
    """
    acc = weights.sum(axis=-1)
    colour = jnp.einsum("rk,rkc->rc", weights, rgb) + (1.0 - acc)[:, None] * background
    depth = jnp.sum(weights * t, axis=-1)
    return colour, depth, acc


def render_rays(
    params: field_lib.Params,
    field_config: field_lib.FieldConfig,
    samples: Samples,
    origins,
    directions,
    background,
):
    """Evaluates the field at the samples and composites.

    Returns:
      dict with rgb (R, 3), depth (R,) metres, opacity (R,), weights (R, K).
    """
    points = origins[:, None, :] + samples.t[..., None] * directions[:, None, :]
    dirs = jnp.broadcast_to(directions[:, None, :], points.shape)
    sigma, rgb = field_lib.evaluate(params, field_config, points, dirs)
    weights = compositing_weights(
        sigma, field_lib.density_lengths(field_config, samples.dt), samples.valid
    )
    colour, depth, acc = composite(weights, rgb, samples.t, background)
    return {"rgb": colour, "depth": depth, "opacity": acc, "weights": weights}
