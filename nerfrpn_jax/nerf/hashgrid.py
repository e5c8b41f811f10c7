"""Multi-resolution hash encoding (instant-ngp / tiny-cuda-nn "HashGrid"), in JAX.

A point ``x`` of the unit cube ``[0, 1]^3`` is encoded by ``n_levels`` grids of growing
resolution. Level ``l`` (0-based) has

* ``scale_l = 2^(l * log2 b) * N_min - 1`` with ``b`` the per-level scale and ``N_min`` the
  base resolution,
* ``res_l = ceil(scale_l) + 1`` grid vertices per axis,
* a table of ``T_l = min(next_multiple(res_l^3, 8), 2^log2_table_size)`` entries of
  ``n_features`` values each.

The point's position in level ``l`` is ``x * scale_l + 0.5``; its 8 surrounding integer
vertices are looked up and blended trilinearly. A vertex ``(i, j, k)`` (uint32) is found at

* ``(i + j * res + k * res^2) mod T_l`` when the table holds all ``res^3`` vertices
  ("dense" level, ``res^3 <= T_l``),
* ``(i * 1 XOR j * 2654435761 XOR k * 805459861) mod T_l`` otherwise (32-bit wrap-around
  products; "hashed" level).

Vertex coordinates may reach ``res`` on the upper faces; the modulo then wraps them like
tiny-cuda-nn does. All tables are concatenated level after level into one
``(sum_l T_l, n_features)`` array (features fastest), which is exactly the hash-grid part of
an instant-ngp ``params_binary`` (see `nerfrpn_jax.nerf.ngp_snapshot`).

The encoding returns ``(..., n_levels * n_features)`` with level 0's features first.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

# Per-axis hash primes of instant-ngp (x, y, z).
HASH_PRIMES = (1, 2654435761, 805459861)

# Init range of the table entries (instant-ngp: uniform in [-1e-4, 1e-4]).
TABLE_INIT_RANGE = 1e-4


def next_multiple(value: int, multiple: int) -> int:
    """The smallest multiple of ``multiple`` that is >= ``value``."""
    return (value + multiple - 1) // multiple * multiple


@dataclasses.dataclass(frozen=True)
class HashGridConfig:
    """Static description of a hash grid (hashable, so it can be a jit static argument).

    Attributes:
      n_levels: number of resolution levels L.
      n_features: features per level F (the encoding is L * F wide).
      log2_table_size: log2 of the largest per-level table (instant-ngp's log2_hashmap_size).
      base_resolution: N_min, the coarsest level's resolution (in unit-cube cells).
      per_level_scale: b, the growth factor between levels; `from_finest` derives it from a
        finest resolution N_max as ``b = exp((ln N_max - ln N_min) / (L - 1))``.
    """

    n_levels: int = 16
    n_features: int = 2
    log2_table_size: int = 16
    base_resolution: int = 16
    per_level_scale: float = 1.3195079565048218  # (1024 / 16) ** (1 / 15)

    def __post_init__(self):
        if self.n_levels < 1 or self.n_features < 1:
            raise ValueError(
                f"HashGridConfig: need n_levels >= 1 and n_features >= 1, found "
                f"{self.n_levels} and {self.n_features}"
            )
        if not 3 <= self.log2_table_size <= 31:
            raise ValueError(
                f"HashGridConfig: log2_table_size must be in [3, 31], found {self.log2_table_size}"
            )
        if self.base_resolution < 1 or not self.per_level_scale >= 1.0:
            raise ValueError(
                "HashGridConfig: need base_resolution >= 1 and per_level_scale >= 1, found "
                f"{self.base_resolution} and {self.per_level_scale}"
            )

    @classmethod
    def from_finest(
        cls,
        *,
        n_levels: int,
        n_features: int,
        log2_table_size: int,
        base_resolution: int,
        finest_resolution: float,
    ) -> "HashGridConfig":
        """A config whose last level has ``finest_resolution`` (N_max) cells per axis."""
        if n_levels == 1:
            b = 1.0
        else:
            b = math.exp((math.log(finest_resolution) - math.log(base_resolution)) / (n_levels - 1))
        return cls(n_levels, n_features, log2_table_size, base_resolution, float(b))

    @property
    def output_dim(self) -> int:
        return self.n_levels * self.n_features

    def level_scales(self) -> np.ndarray:
        """(L,) float64 ``scale_l`` (the point's position on level l is x * scale_l + 0.5)."""
        # Evaluated in float32 like tiny-cuda-nn (exp2f(l * log2f(b)) * N_min - 1).
        log2_b = np.float32(np.log2(np.float32(self.per_level_scale)))
        levels = np.arange(self.n_levels, dtype=np.float32)
        scales = np.exp2(levels * log2_b).astype(np.float32) * np.float32(self.base_resolution)
        return (scales - np.float32(1.0)).astype(np.float32).astype(np.float64)

    def level_resolutions(self) -> np.ndarray:
        """(L,) int64 vertices per axis ``res_l = ceil(scale_l) + 1``."""
        return (np.ceil(self.level_scales()) + 1).astype(np.int64)

    def level_table_sizes(self) -> np.ndarray:
        """(L,) int64 ``T_l = min(next_multiple(res_l^3, 8), 2^log2_table_size)``."""
        cap = 1 << self.log2_table_size
        return np.array(
            [min(next_multiple(int(r) ** 3, 8), cap) for r in self.level_resolutions()], np.int64
        )

    def level_is_dense(self) -> np.ndarray:
        """(L,) bool: the level's table holds every vertex (res^3 <= T_l), no hashing."""
        return self.level_resolutions() ** 3 <= self.level_table_sizes()

    def level_offsets(self) -> np.ndarray:
        """(L + 1,) int64 first row of each level in the concatenated table, then the total."""
        return np.concatenate([[0], np.cumsum(self.level_table_sizes())])

    @property
    def n_entries(self) -> int:
        """Rows of the concatenated table (sum over levels of T_l)."""
        return int(self.level_table_sizes().sum())

    @property
    def n_params(self) -> int:
        return self.n_entries * self.n_features


def init_table(key: jax.Array, config: HashGridConfig) -> jax.Array:
    """(n_entries, F) float32 table, uniform in [-1e-4, 1e-4] like instant-ngp."""
    return jax.random.uniform(
        key,
        (config.n_entries, config.n_features),
        jnp.float32,
        -TABLE_INIT_RANGE,
        TABLE_INIT_RANGE,
    )


# Corner offsets of a unit cell, (8, 3), in the order (dx, dy, dz) with x fastest.
_CORNERS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.uint32)


def vertex_indices(vertices: jax.Array, config: HashGridConfig) -> jax.Array:
    """Table rows of integer grid vertices.

    Args:
      vertices: (..., L, 3) uint32 vertex coordinates, one triple per level.
      config: the grid.

    Returns:
      (..., L) uint32 row in the concatenated table (level offset included).
    """
    res = jnp.asarray(config.level_resolutions().astype(np.uint32))
    size = jnp.asarray(config.level_table_sizes().astype(np.uint32))
    dense = jnp.asarray(config.level_is_dense())
    offset = jnp.asarray(config.level_offsets()[:-1].astype(np.uint32))
    i, j, k = vertices[..., 0], vertices[..., 1], vertices[..., 2]
    dense_index = i + j * res + k * (res * res)
    primes = [jnp.uint32(p) for p in HASH_PRIMES]
    hashed_index = (i * primes[0]) ^ (j * primes[1]) ^ (k * primes[2])
    local = jnp.where(dense, dense_index, hashed_index) % size
    return local + offset


def encode(table: jax.Array, config: HashGridConfig, x: jax.Array) -> jax.Array:
    """Hash-grid features of unit-cube points.

    Args:
      table: (n_entries, F) concatenated level tables.
      config: the grid (static).
      x: (..., 3) positions in the unit cube [0, 1]^3 (not clipped here; values outside
        wrap like tiny-cuda-nn's do).

    Returns:
      (..., L * F) features, level-major (level 0 first), dtype of ``table``.
    """
    if table.shape != (config.n_entries, config.n_features):
        raise ValueError(
            f"hash table: expected shape {(config.n_entries, config.n_features)}, "
            f"found {table.shape}"
        )
    batch_shape = x.shape[:-1]
    x = x.reshape(-1, 3).astype(jnp.float32)
    n = x.shape[0]
    scales = jnp.asarray(config.level_scales().astype(np.float32))
    pos = x[:, None, :] * scales[None, :, None] + 0.5  # (N, L, 3)
    cell = jnp.floor(pos)
    frac = pos - cell
    base = cell.astype(jnp.int32).astype(jnp.uint32)
    vertices = base[:, None, :, :] + jnp.asarray(_CORNERS)[None, :, None, :]  # (N, 8, L, 3)
    rows = vertex_indices(vertices, config).astype(jnp.int32)  # (N, 8, L)
    values = jnp.take(table, rows, axis=0, mode="clip")  # (N, 8, L, F)
    # Trilinear weights, separable per axis; corner c = 4 z + 2 y + x like _CORNERS.
    wx, wy, wz = (jnp.stack([1.0 - frac[..., a], frac[..., a]], axis=1) for a in range(3))
    weights = wz[:, :, None, None] * wy[:, None, :, None] * wx[:, None, None, :]
    weights = weights.reshape(n, 8, config.n_levels).astype(table.dtype)
    features = jnp.einsum("nkl,nklf->nlf", weights, values)
    return features.reshape(*batch_shape, config.output_dim)
