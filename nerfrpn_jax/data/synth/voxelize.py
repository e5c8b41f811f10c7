"""The oracle grid: voxelisation of all parts into anti-aliased alpha (covered volume fraction) on
voxel centres, plus albedo.

Every voxel's alpha is the fraction of the voxel's volume covered by solid parts, computed
analytically per part instead of by supersampling the whole grid:

* boxes: the product, over the part's local x, y, z axes, of the 1D overlap between the
  part's extent and a voxel-wide window centred at the voxel centre's local coordinate.
  This is the exact covered fraction for grid-aligned boxes (walls, most furniture) and a
  close approximation (the window is not rotated) for yawed ones;
* upright frusta: a ``supersample``^2 grid of sub-samples in x, y (times the exact 1D overlap
  in z for plain cylinders, or ``supersample`` sub-samples in z for tapered ones).

Fractions of different parts add (capped at 1): parts of one room touch but do not overlap
in volume, so the sum is the covered fraction. The voxel's colour is the albedo of the part
covering most of it, evaluated at the voxel centre (solid textures, see `textures`).

Grids keep the room's aspect ratio with exactly cubic voxels: the longest side of the
world box has ``max_res`` voxels, the others ``ceil(extent / voxel_size)``, and the box is
grown symmetrically to a whole number of voxels (so `GridFrame` maps yawed boxes exactly).
"""

from __future__ import annotations

import numpy as np

from nerfrpn_jax.boxes.convention import GridFrame
from nerfrpn_jax.data.synth.primitives import BOX, PartTable
from nerfrpn_jax.data.synth.textures import albedo


def cubic_grid_frame(world_min, world_max, max_res: int) -> GridFrame:
    """A grid of cubic voxels covering [world_min, world_max] (metres), longest side max_res.

    Returns a `GridFrame` whose box contains the requested one, grown symmetrically on the
    shorter axes to a whole number of voxels.
    """
    lo = np.asarray(world_min, np.float64)
    hi = np.asarray(world_max, np.float64)
    if max_res < 4:
        raise ValueError(f"cubic_grid_frame: max_res must be >= 4, found {max_res}")
    if lo.shape != (3,) or hi.shape != (3,) or (hi <= lo).any():
        raise ValueError(f"cubic_grid_frame: need (3,) world_min < world_max, found {lo}, {hi}")
    extent = hi - lo
    voxel = extent.max() / max_res
    res = np.minimum(np.ceil(extent / voxel - 1e-6).astype(int), max_res)
    centre = 0.5 * (lo + hi)
    half = 0.5 * res * voxel
    return GridFrame(tuple(centre - half), tuple(centre + half), tuple(int(r) for r in res))


def _overlap_1d(x: np.ndarray, half_extent: float, voxel: float) -> np.ndarray:
    """Fraction of the window [x - voxel/2, x + voxel/2] inside [-half_extent, half_extent]."""
    upper = np.minimum(x + 0.5 * voxel, half_extent)
    lower = np.maximum(x - 0.5 * voxel, -half_extent)
    return np.clip(upper - lower, 0.0, voxel) / voxel


def voxelize_alpha(parts: PartTable, frame: GridFrame, supersample: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Anti-aliased occupancy of ``parts`` on the voxel centres of ``frame``.

    Args:
      parts: the room's parts (world metres).
      frame: the grid; its voxels must be cubic (see `cubic_grid_frame`).
      supersample: sub-samples per axis for frusta (cost grows with its square or cube).

    Returns:
      alpha: (W, L, H) float32 covered fraction in [0, 1].
      part_id: (W, L, H) int32 index of the part covering most of each voxel, -1 where empty.
    """
    vs = frame.voxel_size
    if not np.allclose(vs, vs[0], rtol=1e-6):
        raise ValueError(f"voxelize_alpha: voxels must be cubic, found sizes {vs}")
    v = float(vs[0])
    res = np.asarray(frame.resolution)
    origin = np.asarray(frame.bbox_min)
    alpha = np.zeros(tuple(res), np.float32)
    best = np.zeros(tuple(res), np.float32)
    part_id = np.full(tuple(res), -1, np.int32)
    lo, hi = parts.world_aabb()
    i0 = np.clip(np.floor((lo - origin) / v).astype(int), 0, res)
    i1 = np.clip(np.ceil((hi - origin) / v).astype(int), 0, res)
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5  # sub-sample offsets in voxels
    for p in range(len(parts)):
        if (i1[p] <= i0[p]).any():
            continue
        centres = [
            origin[a] + (np.arange(i0[p, a], i1[p, a]) + 0.5) * v - parts.centre[p, a] for a in range(3)
        ]
        dx, dy, dz = centres
        c, s = np.cos(parts.yaw[p]), np.sin(parts.yaw[p])
        lx = c * dx[:, None] + s * dy[None, :]  # (nx, ny) local coordinates of voxel centres
        ly = -s * dx[:, None] + c * dy[None, :]
        half = 0.5 * parts.size[p]
        if parts.kind[p] == BOX:
            occ_xy = _overlap_1d(lx, half[0], v) * _overlap_1d(ly, half[1], v)
            occ = occ_xy[:, :, None] * _overlap_1d(dz, half[2], v)[None, None, :]
        else:
            # Sub-sample positions in world xy, rotated into the local frame.
            ox, oy = np.meshgrid(sub * v, sub * v, indexing="ij")
            ox, oy = ox.reshape(-1), oy.reshape(-1)  # (S^2,)
            sx = lx[..., None] + (c * ox + s * oy)
            sy = ly[..., None] + (-s * ox + c * oy)
            r2 = (sx / half[0]) ** 2 + (sy / half[1]) ** 2  # (nx, ny, S^2)
            t_bot, t_top = parts.taper[p]
            if t_bot == t_top:
                occ_xy = (r2 <= t_bot * t_bot).mean(-1)
                occ = occ_xy[:, :, None] * _overlap_1d(dz, half[2], v)[None, None, :]
            else:
                zs = dz[:, None] + sub[None, :] * v  # (nz, S)
                inside_z = np.abs(zs) <= half[2]
                scale = t_bot + (t_top - t_bot) * np.clip(zs / (2 * half[2]) + 0.5, 0.0, 1.0)
                hit = (r2[:, :, None, :, None] <= (scale * scale)[None, None, :, None, :]) & inside_z[
                    None, None, :, None, :
                ]
                occ = hit.mean(axis=(-1, -2))
        occ = occ.astype(np.float32)
        sl = tuple(slice(i0[p, a], i1[p, a]) for a in range(3))
        alpha[sl] += occ
        better = occ > best[sl]
        best[sl] = np.where(better, occ, best[sl])
        part_id[sl] = np.where(better, p, part_id[sl])
    np.minimum(alpha, 1.0, out=alpha)
    return alpha, part_id


def voxel_albedo(parts: PartTable, frame: GridFrame, part_id: np.ndarray) -> np.ndarray:
    """(W, L, H, 3) float32 albedo of each voxel's dominant part at the voxel centre; 0 where empty."""
    rgb = np.zeros(part_id.shape + (3,), np.float32)
    idx = np.nonzero(part_id >= 0)
    ids = part_id[idx]
    centres = np.asarray(frame.bbox_min) + (np.stack(idx, axis=1) + 0.5) * frame.voxel_size
    local = parts.to_local(ids, centres)
    rgb[idx] = albedo(
        local,
        parts.colour_a[ids],
        parts.colour_b[ids],
        parts.pattern[ids],
        parts.pattern_scale[ids],
        parts.pattern_axis[ids],
        parts.seed[ids],
    )
    return rgb
