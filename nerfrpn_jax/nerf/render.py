"""Volume rendering with static shapes: occupancy-guided sample placement and compositing.

Every ray gets the same number of field evaluations ``n_samples`` (K), so the train step
has one shape. Placement along a ray inside the scene box ``[t_near, t_far]``:

1. ``n_candidates`` (C) equal bins split the ray; the bin centres are looked up in the
   occupancy grid (a gather, no network). A bin is kept when its cell is occupied and the
   transmittance estimated from the grid's stored densities in front of it is above
   ``transmittance_min``: bins far behind the first surface get no samples. Each grid
   cell contributes at most ``cell_tau_cap`` optical depth to that estimate, so a cell
   made dense by a thin structure (a chair leg) cannot hide what lies behind it; with the
   default cap of 1 the estimate cuts a ray only after ~9 dense cells. (A cell holding a
   surface is dense although a ray grazing it passes in front of the surface: with a cap of
   4, rays at grazing angles to floors and walls were cut before their true hit, rendered
   the background colour and taught the field floaters; the cap of 1 gained 3.8 dB held-out
   PSNR on the bench room.) This gives ``n`` kept bins.
2. If ``n <= K``, slot j takes the j-th occupied bin (slots j >= n are masked out) and a
   step of one bin. If ``n > K``, the occupied bins are subsampled evenly: slot j takes
   occupied bin ``floor((j + u) n / K)`` and stands for ``n / K`` bins of length. Either
   way the samples cover exactly the occupied length of the ray, in order.
3. The point is placed at a uniform random (training) or central (evaluation) offset
   inside its bin.

With a blank occupancy grid (all cells occupied) and no transmittance cut this is stratified
sampling with K strata (the grid's initial density makes the cut end rays part-way); as the
grid empties, samples concentrate where there is matter. `stratified_samples` is
the plain scheme without skipping (the benchmark's baseline).

Compaction: rays differ in how many of their K slots are valid. In training,
`render_rays` evaluates the field only at the first ``R * sample_budget`` valid samples
of the batch (a static-size buffer, scattered back to (R, K)); rays that did not fit are
left out of the loss. So K can be generous while the cost per step stays fixed.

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
      transmittance_min: bins behind an estimated transmittance below this get no samples
        (0 disables the cut).
      cell_tau_cap: most optical depth one occupancy cell adds to the estimate.
      sample_budget: average field evaluations per ray when training (0: all n_samples
        slots); see `render_rays`.
    """

    n_candidates: int = 256
    n_samples: int = 32
    near: float = 0.02
    skip_empty: bool = True
    transmittance_min: float = 1e-4
    cell_tau_cap: float = 1.0
    sample_budget: int = 0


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
    randomized: bool = True, length_scale: float = 1.0,
) -> Samples:
    """K samples per ray in the occupied part of [t_near, t_far] (see the module docstring).

    ``length_scale`` converts world metres to the length unit of the grid's densities
    (the field's scale).
    """
    c, k = config.n_candidates, config.n_samples
    r = origins.shape[0]
    length = jnp.maximum(t_far - t_near, 0.0)
    step = length / c  # (R,)
    centres = t_near[:, None] + (jnp.arange(c) + 0.5) * step[:, None]  # (R, C)
    points = origins[:, None, :] + centres[..., None] * directions[:, None, :]
    occ, density = occupancy.lookup(grid, points)
    occ = occ & (length[:, None] > 0)  # (R, C)
    if config.transmittance_min > 0:
        cell = jnp.min(grid.bbox_max - grid.bbox_min) / grid.occupied.shape[0]
        bin_cap = config.cell_tau_cap * step / cell  # (R,) optical depth cap per bin
        tau = jnp.minimum(density * (step * length_scale)[:, None], bin_cap[:, None])
        tau = jnp.where(occ, tau, 0.0)
        before = jnp.cumsum(tau, axis=-1) - tau
        occ = occ & (before < -jnp.log(config.transmittance_min))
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
    # Exclusive sum by shifting (not cumsum - tau, which is inf - inf = NaN for an inf tau).
    before = jnp.concatenate([jnp.zeros_like(tau[..., :1]), jnp.cumsum(tau[..., :-1], axis=-1)], axis=-1)
    return jnp.exp(-before) * alpha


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
    sample_budget: int = 0,
):
    """Evaluates the field at the samples and composites.

    Args:
      samples: (R, K) sample positions and validity.
      origins, directions: (R, 3) world rays.
      background: (3,) or (R, 3).
      sample_budget: 0 evaluates the field at all R * K slots. Otherwise only the first
        ``R * sample_budget`` valid samples of the batch (in ray order) are evaluated
        (compacted into a buffer of that static size); rays with valid samples beyond
        the budget are flagged incomplete (their colour is not trustworthy).

    Returns:
      dict with rgb (R, 3), depth (R,) metres, opacity (R,), weights (R, K), complete
      (R,) bool and evaluated (scalar, samples the field was evaluated at).
    """
    r, k = samples.t.shape
    points = origins[:, None, :] + samples.t[..., None] * directions[:, None, :]
    budget = r * sample_budget
    if sample_budget <= 0 or budget >= r * k:
        dirs = jnp.broadcast_to(directions[:, None, :], points.shape)
        sigma, rgb = field_lib.evaluate(params, field_config, points, dirs)
        valid = samples.valid
        complete = jnp.ones((r,), bool)
        evaluated = jnp.asarray(r * k)
    else:
        flat_valid = samples.valid.reshape(-1)
        # Indices of the first `budget` valid slots; padding points at a dummy slot r * k.
        idx = jnp.nonzero(flat_valid, size=budget, fill_value=r * k)[0]
        pad = lambda a: jnp.concatenate([a, jnp.zeros((1,) + a.shape[1:], a.dtype)])  # noqa: E731
        pts = pad(points.reshape(-1, 3))[idx]
        dirs = pad(jnp.repeat(directions, k, axis=0))[idx]
        sigma_c, rgb_c = field_lib.evaluate(params, field_config, pts, dirs)
        sigma = jnp.zeros((r * k + 1,), sigma_c.dtype).at[idx].set(sigma_c)[:-1].reshape(r, k)
        rgb = jnp.zeros((r * k + 1, 3), rgb_c.dtype).at[idx].set(rgb_c)[:-1].reshape(r, k, 3)
        included = jnp.zeros((r * k + 1,), bool).at[idx].set(True)[:-1].reshape(r, k)
        valid = samples.valid & included
        complete = jnp.all(included | ~samples.valid, axis=-1)
        evaluated = jnp.minimum(jnp.sum(flat_valid), budget)
    weights = compositing_weights(sigma, field_lib.density_lengths(field_config, samples.dt), valid)
    colour, depth, acc = composite(weights, rgb, samples.t, background)
    return {"rgb": colour, "depth": depth, "opacity": acc, "weights": weights,
            "complete": complete, "evaluated": evaluated}
