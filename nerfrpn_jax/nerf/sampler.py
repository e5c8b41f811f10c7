"""Sampling a field on the detection grid (paper Sec. 3.1).

The grid is a `nerfrpn_jax.boxes.GridFrame`: a world box (metres) split into (W, L, H)
voxels along (x, y, z); samples are taken at voxel centres ``bbox_min + (i + 0.5) *
voxel_size``, so voxel coordinates follow the released convention (voxel i covers
[i, i + 1)). `grid_for_box` makes the grid of the paper: the scene box slightly enlarged,
cubic voxels, the longest side ``max_res`` voxels and the others proportional.

Each voxel gets ``(r, g, b, alpha)``:

* RGB is the field's colour averaged over a set of view directions: the training cameras'
  viewing directions when known, else directions spread uniformly on the sphere
  (`sphere_directions`).
* alpha is ``clip(1 - exp(-sigma * delta), 0, 1)`` with ``delta = 0.01`` (the paper's
  formula, `nerfrpn_jax.data.density` mode "sigma"), sigma in field units (the convention
  of instant-ngp, so a grid from an imported snapshot reads like the released 3D-FRONT
  grids). ``density_out="ngp_exp"`` instead stores the raw pre-exp value ``log sigma``
  (mode "ngp_exp", which converts to the same alpha for delta = 0.01).

`sample_grid` is a pure, differentiable function of the field parameters (a `lax.map` over
chunks of voxels), so sampling and a detector can share one traced graph;
`sample_grid_chunked` computes the same values chunk by chunk on the host with a progress
bar, for large grids from the command line.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.data.density import density_to_alpha_jnp
from nerfrpn_jax.nerf import field as field_lib

DENSITY_OUTPUTS = ("alpha", "ngp_exp")
DEFAULT_DELTA = 0.01
DEFAULT_ENLARGE = 0.02  # fraction of each extent added on every side of the scene box
MAX_VIEW_DIRECTIONS = 32
# Raw log density stored outside the field's cube (exp(-30) / 100 gives alpha ~ 1e-15).
RAW_EMPTY = -30.0
# Chunk sizes are chosen so that chunk * n_directions * width floats stay ~64 MB.
_CHUNK_BUDGET = 1 << 18


def grid_for_box(bbox_min, bbox_max, max_res: int, enlarge: float = DEFAULT_ENLARGE) -> GridFrame:
    """The sampling grid of a world box (metres).

    The box is grown by ``enlarge`` of its extent on every side; voxels are cubes of side
    ``longest extent / max_res``; the other axes get ``ceil(extent / voxel)`` voxels and
    the box is grown symmetrically to whole voxels.
    """
    lo = np.asarray(bbox_min, np.float64).reshape(3)
    hi = np.asarray(bbox_max, np.float64).reshape(3)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi > lo).all()):
        raise ValueError(f"grid_for_box: need finite bbox_min < bbox_max, found {lo}, {hi}")
    if max_res < 1:
        raise ValueError(f"grid_for_box: max_res must be >= 1, found {max_res}")
    pad = (hi - lo) * enlarge
    lo, hi = lo - pad, hi + pad
    voxel = (hi - lo).max() / max_res
    res = np.clip(np.ceil((hi - lo) / voxel - 1e-6).astype(int), 1, max_res)
    centre, half = (lo + hi) / 2.0, res * voxel / 2.0
    return GridFrame(tuple(centre - half), tuple(centre + half), tuple(int(r) for r in res))


def voxel_centres(grid: GridFrame) -> np.ndarray:
    """(W, L, H, 3) float32 world coordinates (metres) of the voxel centres."""
    axes = [
        grid.bbox_min[a] + (np.arange(grid.resolution[a]) + 0.5) * grid.voxel_size[a]
        for a in range(3)
    ]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) float32 unit vectors spread evenly on the sphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1).astype(np.float32)


def view_directions(camera_forward: np.ndarray | None, max_directions: int = MAX_VIEW_DIRECTIONS) -> np.ndarray:
    """The directions RGB is averaged over: (D, 3) float32 unit vectors.

    Args:
      camera_forward: (N, 3) viewing directions of the training cameras, or None (or
        empty) when the poses are unknown.
      max_directions: at most this many; more cameras are subsampled evenly.
    """
    if camera_forward is None or len(camera_forward) == 0:
        return sphere_directions(max_directions)
    d = np.asarray(camera_forward, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    if len(d) > max_directions:
        d = d[np.linspace(0, len(d) - 1, max_directions).round().astype(int)]
    return d.astype(np.float32)


def _voxel_values(params, field_config, points, directions, density_out, delta):
    """(N, 3) world points -> (N, 4) RGB + alpha (or raw log density)."""
    sigma, g = field_lib.geometry(params, field_config, points)
    rgb = field_lib.colour_multi_view(params, field_config, g, directions)
    if density_out == "alpha":
        density = density_to_alpha_jnp(sigma, "sigma", delta=delta)
    else:
        density = jnp.where(sigma > 0, g[..., 0], RAW_EMPTY)
    return jnp.concatenate([jnp.clip(rgb, 0.0, 1.0), density[:, None]], axis=-1)


def default_chunk(n_directions: int, width: int) -> int:
    return int(max(1024, 2 ** math.floor(math.log2(max(_CHUNK_BUDGET * 64 // (n_directions * width), 1)))))


def _check(grid: GridFrame, density_out: str, directions):
    if not isinstance(grid, GridFrame):
        raise ValueError(f"sample_grid: grid must be a GridFrame, found {type(grid).__name__}")
    if density_out not in DENSITY_OUTPUTS:
        raise ValueError(f"sample_grid: density_out must be one of {DENSITY_OUTPUTS}, found {density_out!r}")
    if directions.ndim != 2 or directions.shape[-1] != 3 or directions.shape[0] < 1:
        raise ValueError(f"sample_grid: directions must be (D, 3) with D >= 1, found {directions.shape}")


def sample_grid(
    field_params,
    field_config: field_lib.FieldConfig,
    grid: GridFrame,
    directions,
    *,
    density_out: str = "alpha",
    delta: float = DEFAULT_DELTA,
    chunk: int | None = None,
):
    """Samples the field on the voxel centres of ``grid`` (pure; jit/grad-able).

    Args:
      field_params: the field's parameter pytree.
      field_config, grid: static (hashable) descriptions of the field and the grid.
      directions: (D, 3) unit world view directions RGB is averaged over.
      density_out: "alpha" (paper formula with ``delta``) or "ngp_exp" (raw log sigma;
        `RAW_EMPTY` outside the field's cube).
      delta: the paper's step length, field units.
      chunk: voxels per `lax.map` step (default: from the number of directions).

    Returns:
      (W, L, H, 4) float32 rgbsigma: RGB clipped to [0, 1] and the density channel.
    """
    directions = jnp.asarray(directions, jnp.float32)
    _check(grid, density_out, directions)
    chunk = chunk or default_chunk(directions.shape[0], field_config.width)
    w, l, h = grid.resolution
    n = w * l * h
    chunk = min(chunk, n)
    n_chunks = -(-n // chunk)
    centres = jnp.asarray(voxel_centres(grid).reshape(-1, 3))
    centres = jnp.concatenate([centres, jnp.zeros((n_chunks * chunk - n, 3), jnp.float32)])
    values = jax.lax.map(
        lambda pts: _voxel_values(field_params, field_config, pts, directions, density_out, delta),
        centres.reshape(n_chunks, chunk, 3),
    )
    return values.reshape(-1, 4)[:n].reshape(w, l, h, 4)


@functools.partial(jax.jit, static_argnames=("field_config", "density_out", "delta"))
def _sample_chunk(params, points, directions, *, field_config, density_out, delta):
    return _voxel_values(params, field_config, points, directions, density_out, delta)


def sample_grid_chunked(
    field_params,
    field_config: field_lib.FieldConfig,
    grid: GridFrame,
    directions,
    *,
    density_out: str = "alpha",
    delta: float = DEFAULT_DELTA,
    chunk: int | None = None,
    progress: bool = True,
) -> np.ndarray:
    """`sample_grid` computed chunk by chunk on the host (tqdm progress); numpy output."""
    from tqdm import tqdm

    directions = jnp.asarray(directions, jnp.float32)
    _check(grid, density_out, directions)
    chunk = chunk or default_chunk(directions.shape[0], field_config.width)
    centres = voxel_centres(grid).reshape(-1, 3)
    n = len(centres)
    out = np.empty((n, 4), np.float32)
    for start in tqdm(range(0, n, chunk), desc="nerf sample", disable=not progress, unit="chunk"):
        pts = centres[start : start + chunk]
        m = len(pts)
        if m < chunk:
            pts = np.concatenate([pts, np.zeros((chunk - m, 3), np.float32)])
        values = _sample_chunk(
            field_params, pts, directions,
            field_config=field_config, density_out=density_out, delta=delta,
        )
        out[start : start + m] = np.asarray(values)[:m]
    return out.reshape(*grid.resolution, 4)
