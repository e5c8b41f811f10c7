"""Occupancy grid for empty-space skipping (instant-ngp's density grid, one cascade).

A ``G^3`` grid of cells spans the scene's world box. Each cell keeps an exponential moving
maximum of the field's density: an update decays every cell by ``decay`` and takes the
maximum with the density at one random point inside each of a random subset of cells.
A cell is occupied when its density exceeds ``min(threshold, mean density)`` (the mean
keeps some cells occupied while the field is still blank).

The grid starts with every cell occupied at ``initial_density``, above the threshold: a
cell the field leaves empty only drops out after ``log(initial / threshold) / -log(decay)``
updates, which gives the blank field time to grow density wherever there is matter (a
cell dropped too early would never be sampled again). Each cell also keeps the last
density evaluated in it (``recent``), which follows the field without the moving max's
lag; the renderer's transmittance estimate uses it.

Densities are per field unit length (see `nerfrpn_jax.nerf.field`); the default threshold
is instant-ngp's, an optical depth of 0.01 over its minimum step ``sqrt(3) / 1024`` of the
unit cube.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from nerfrpn_jax.nerf import field as field_lib


@dataclasses.dataclass(frozen=True)
class OccupancyConfig:
    """Attributes:
      resolution: G, cells per axis over the world box.
      decay: per-update decay of the stored densities.
      threshold: density (per field unit) above which a cell is occupied.
      update_fraction: fraction of cells evaluated per update (the rest only decay).
      initial_density: density every cell starts with (see the module docstring).
    """

    resolution: int = 64
    decay: float = 0.95
    threshold: float = 0.01 / (math.sqrt(3.0) / 1024.0)
    update_fraction: float = 0.25
    initial_density: float = 16.0


class OccupancyGrid(NamedTuple):
    """density: (G, G, G) float32 moving max of sigma; occupied: (G, G, G) bool;
    recent: (G, G, G) float32 last sigma evaluated per cell;
    bbox_min, bbox_max: (3,) float32 world box (metres) spanned by the grid, axes (x, y, z).
    Densities are per field unit length."""

    density: jax.Array
    occupied: jax.Array
    recent: jax.Array
    bbox_min: jax.Array
    bbox_max: jax.Array


def init_grid(config: OccupancyConfig, bbox_min, bbox_max) -> OccupancyGrid:
    """A grid with every cell occupied at ``config.initial_density``."""
    g = config.resolution
    return OccupancyGrid(
        density=jnp.full((g, g, g), config.initial_density, jnp.float32),
        occupied=jnp.ones((g, g, g), bool),
        recent=jnp.full((g, g, g), config.initial_density, jnp.float32),
        bbox_min=jnp.asarray(bbox_min, jnp.float32),
        bbox_max=jnp.asarray(bbox_max, jnp.float32),
    )


def cell_of(grid: OccupancyGrid, points: jax.Array) -> jax.Array:
    """(..., 3) world points -> (..., 3) int32 cell indices, clipped to the grid."""
    g = grid.occupied.shape[0]
    rel = (points - grid.bbox_min) / (grid.bbox_max - grid.bbox_min)
    return jnp.clip(jnp.floor(rel * g).astype(jnp.int32), 0, g - 1)


def lookup(grid: OccupancyGrid, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(..., 3) world points -> occupied (...,) bool and recent density (...,) float32.

    Points outside the box are not occupied and have density 0.
    """
    rel = (points - grid.bbox_min) / (grid.bbox_max - grid.bbox_min)
    inside = jnp.all((rel >= 0.0) & (rel < 1.0), axis=-1)
    c = cell_of(grid, points)
    occupied = inside & grid.occupied[c[..., 0], c[..., 1], c[..., 2]]
    density = jnp.where(inside, grid.recent[c[..., 0], c[..., 1], c[..., 2]], 0.0)
    return occupied, density


def update(
    key: jax.Array,
    grid: OccupancyGrid,
    params: field_lib.Params,
    field_config: field_lib.FieldConfig,
    config: OccupancyConfig,
) -> OccupancyGrid:
    """One moving-max update from the field's current density (not differentiated)."""
    g = config.resolution
    n_cells = g**3
    n_eval = max(1, int(round(config.update_fraction * n_cells)))
    k_cells, k_jitter = jax.random.split(key)
    cells = jax.random.choice(k_cells, n_cells, (n_eval,), replace=False)
    ijk = jnp.stack(jnp.unravel_index(cells, (g, g, g)), axis=-1).astype(jnp.float32)
    jitter = jax.random.uniform(k_jitter, (n_eval, 3))
    points = grid.bbox_min + (ijk + jitter) / g * (grid.bbox_max - grid.bbox_min)
    sigma, _ = field_lib.geometry(jax.lax.stop_gradient(params), field_config, points)
    flat = grid.density.reshape(-1) * config.decay
    flat = flat.at[cells].max(sigma)
    density = flat.reshape(g, g, g)
    recent = grid.recent.reshape(-1).at[cells].set(sigma).reshape(g, g, g)
    threshold = jnp.minimum(config.threshold, density.mean())
    return grid._replace(density=density, occupied=density > threshold, recent=recent)


def occupied_fraction(grid: OccupancyGrid) -> jax.Array:
    return grid.occupied.mean()
