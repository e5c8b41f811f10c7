"""Rotated 3D RoI align: features of yaw-oriented boxes pooled to a fixed S x S x S grid.

Frames and units. RoIs are boxes ``(x, y, z, w, l, h, theta)`` of `nerfrpn_jax.boxes` in VOXELS
of the detector's input grid (centre, full sizes, yaw about +z counter-clockwise). A feature
level of stride ``s`` is an array ``(W_l, L_l, H_l, C)``; its cell ``j`` covers input voxels
``[j s, (j + 1) s)`` on each axis and its value sits at the cell centre ``(j + 0.5) s`` (the
FCOS locations' convention). An input-voxel point ``p`` therefore has the continuous cell
coordinate ``q = p / s - 0.5``. Any (W_l, L_l, H_l) is fine, cubes or not.

Sampling. Each RoI is enlarged by ``enlarge`` (1.2) in all three sizes about its centre and
divided into ``S^3`` equal bins (``S = output_size``, 3) along its own axes (w, l, h); each bin
holds ``r^3`` sample points (``r = sampling_ratio``, 2) at the centres of an ``r^3`` sub-grid.
A point with local coordinates ``(a, b, c)`` (voxels, in the RoI frame) lies at
``centre + a (cos, sin, 0) + b (-sin, cos, 0) + c (0, 0, 1)``.

Interpolation and zero padding. The value at ``q`` is the true trilinear interpolation of the
eight surrounding cell centres, where every cell outside the volume (or outside the scene, see
``scene_size``) counts as zero: the volume is extended by zeros, so values fall linearly to 0
over the half cell beyond the outermost centres and are exactly 0 one cell beyond them. Inside
the hull of the cell centres (``0 <= q <= n - 1`` per axis) interpolation is exact for linear
features. RoIs partly (or wholly) outside the volume thus get zero-padded bins, and those zeros
take part in the pooling, max or average, as the paper's "pad the RoI feature volume with zero
before pooling".

Pooling: ``"max"`` or ``"avg"`` over each bin's ``r^3`` samples. Output ``(N, S, S, S, C)``,
bins ordered along the RoI's local (w, l, h) axes (index 0 at the ``-w/2, -l/2, -h/2`` end), so
the features rotate with the RoI.

FPN level (`roi_levels`, the FPN paper's eq. 1 made 3D, as the authors' ``LevelMapper``): with
``size = (w l h)^(1/3)`` of the un-enlarged RoI (input voxels), the target level is
``k = floor(canonical_level + log2(size / canonical_scale))`` where level ``k`` has stride
``2^k``; the RoI reads the pyramid level whose stride is ``2^k``, clamped to the finest and
coarsest available. Defaults (the reference's) ``canonical_scale = 160``, ``canonical_level = 4``:
RoIs under 80 voxels read stride 4, 80-160 stride 8, 160-320 stride 16, larger stride 32.
``level_mode="all"`` instead pools every level and concatenates them on the channel axis
(fine to coarse), ``(N, S, S, S, L * C)``.

Batches: ``jax.vmap(lambda feats, rois, size: multilevel_roi_align(feats, rois, strides,
scene_size=size))`` over a list of (B, W_l, L_l, H_l, C) levels, (B, N, 7) RoIs and (B, 3) sizes.

Everything is pure jnp with static shapes: jit-able, vmap-able over RoIs or scenes,
differentiable in the features (the gathers' transpose is a scatter-add). Memory is
``O(N S^3 C)``: the ``r^3`` sub-samples are accumulated one at a time by a `lax.scan`, the
8 interpolation corners one at a time inside it; chunk the RoIs (``lax.map``) if that is still
too much.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import convention as cv

POOL_MODES = ("max", "avg")
LEVEL_MODES = ("size", "all")
DEFAULT_ENLARGE = 1.2
CANONICAL_SCALE = 160.0  # voxels (the reference's LevelMapper)
CANONICAL_LEVEL = 4  # log2 of the stride a RoI of CANONICAL_SCALE reads


def _check_args(output_size, sampling_ratio, pool, enlarge):
    if int(output_size) < 1 or int(sampling_ratio) < 1:
        raise ValueError(f"roi_align: output_size and sampling_ratio must be >= 1, found "
                         f"{output_size} and {sampling_ratio}")
    if pool not in POOL_MODES:
        raise ValueError(f"roi_align: pool must be one of {POOL_MODES}, found {pool!r}")
    if not enlarge > 0:
        raise ValueError(f"roi_align: enlarge must be > 0, found {enlarge}")


def _check_features(features, name):
    if features.ndim != 4:
        raise ValueError(f"{name}: expected features (W, L, H, C), found shape {tuple(features.shape)}")


def _check_rois(rois, name):
    if rois.ndim != 2 or rois.shape[-1] != cv.BOX_DIM:
        raise ValueError(f"{name}: expected rois (N, 7), found shape {tuple(rois.shape)}")


def sample_offsets(output_size: int, sampling_ratio: int) -> np.ndarray:
    """Sample positions along one axis as fractions of the (enlarged) RoI size.

    Returns:
      (S, r) float32 in (-0.5, 0.5): bin ``b``'s sample ``k`` at ``(b + (k + 0.5) / r) / S - 0.5``.
    """
    s, r = int(output_size), int(sampling_ratio)
    b = np.arange(s)[:, None]
    k = np.arange(r)[None, :]
    return ((b + (k + 0.5) / r) / s - 0.5).astype(np.float32)


def _points(rois, enlarge, frac):
    """World (input-voxel) points of local fractions ``frac`` (..., 3) of each RoI.

    rois (N, 7) and frac (P, 3) -> (N, P, 3)."""
    size = rois[:, None, cv.W:cv.THETA] * enlarge  # (N, 1, 3)
    local = frac[None] * size  # (N, P, 3)
    c, s = jnp.cos(rois[:, None, cv.THETA]), jnp.sin(rois[:, None, cv.THETA])
    x = rois[:, None, cv.X] + c * local[..., 0] - s * local[..., 1]
    y = rois[:, None, cv.Y] + s * local[..., 0] + c * local[..., 1]
    z = rois[:, None, cv.Z] + local[..., 2]
    return jnp.stack([x, y, z], axis=-1)


_CORNERS = np.array(list(np.ndindex(2, 2, 2)), np.int32)  # (8, 3)


def _trilinear(flat, q, dims, offset, valid_cells):
    """Trilinear interpolation with zeros outside the volume.

    Args:
      flat: (T, C) one or several levels' cells, each level flattened in (W, L, H) order.
      q: (N, P, 3) continuous cell coordinates (cell centres at integers).
      dims: (N, 1, 3) int32 cells per axis of the level each RoI reads.
      offset: (N, 1) int32 first row of that level in ``flat``.
      valid_cells: (N, 1, 3) int32 cells per axis that count as inside (<= dims).

    Returns:
      (N, P, C).
    """
    lo = jnp.floor(q)
    frac = q - lo
    lo = lo.astype(jnp.int32)
    out = None
    for bits in _CORNERS:  # one (N, P, C) gather per corner
        idx = lo + bits
        weight = jnp.prod(jnp.where(bits == 1, frac, 1.0 - frac), axis=-1)  # (N, P)
        inside = jnp.all((idx >= 0) & (idx < valid_cells), axis=-1)
        idx = jnp.clip(idx, 0, dims - 1)
        row = offset + (idx[..., 0] * dims[..., 1] + idx[..., 1]) * dims[..., 2] + idx[..., 2]
        term = jnp.where(inside, weight, 0.0).astype(flat.dtype)[..., None] * flat[row]
        out = term if out is None else out + term
    return out


@functools.partial(jax.jit, static_argnames=("output_size", "sampling_ratio", "pool", "enlarge"))
def _pool_level(flat, rois, dims, offset, valid_cells, stride, output_size, sampling_ratio,
                pool, enlarge):
    """Pooled features (N, S, S, S, C) from the level(s) described per RoI.

    The r^3 sub-samples of every bin are visited by a `lax.scan` (one compiled body, one
    (N, S^3, C) accumulator)."""
    s, r = int(output_size), int(sampling_ratio)
    offs = sample_offsets(s, r)  # (S, r)
    bins = np.array(list(np.ndindex(s, s, s)))  # (S^3, 3)
    subs = np.array(list(np.ndindex(r, r, r)))  # (r^3, 3)
    fracs = np.stack([offs[bins[None, :, a], subs[:, None, a]] for a in range(3)], -1)

    def body(acc, frac):
        q = _points(rois, enlarge, frac) / stride - 0.5
        v = _trilinear(flat, q, dims, offset, valid_cells)
        return (jnp.maximum(acc, v) if pool == "max" else acc + v), None

    n, c = rois.shape[0], flat.shape[-1]
    init = jnp.full((n, s ** 3, c), -jnp.inf if pool == "max" else 0.0, flat.dtype)
    acc, _ = jax.lax.scan(body, init, jnp.asarray(fracs))  # fracs: (r^3, S^3, 3)
    if pool == "avg":
        acc = acc / float(r ** 3)
    return acc.reshape((n, s, s, s, c))


def _valid_cells(shape, stride, scene_size):
    """Cells per axis counted as inside: all, or those a scene of ``scene_size`` voxels touches."""
    dims = jnp.asarray(shape, jnp.int32)
    if scene_size is None:
        return dims
    cells = jnp.ceil(jnp.asarray(scene_size, jnp.float32) / stride).astype(jnp.int32)
    return jnp.minimum(cells, dims)


def roi_align_3d(features, rois, stride: float, *, output_size: int = 3, sampling_ratio: int = 2,
                 pool: str = "max", enlarge: float = DEFAULT_ENLARGE, scene_size=None):
    """Rotated RoI align on one feature level of one scene (module doc).

    Args:
      features: (W_l, L_l, H_l, C) feature volume of stride ``stride``.
      rois: (N, 7) boxes in input voxels.
      stride: input voxels per feature cell.
      output_size: S bins per axis. sampling_ratio: r samples per bin per axis.
      pool: ``"max"`` or ``"avg"``. enlarge: size factor applied to every RoI.
      scene_size: optional (3,) unpadded scene size (W, L, H) in input voxels; cells that lie
        wholly beyond it (index >= ceil(scene_size / stride)) count as zero like outside cells.

    Returns:
      (N, S, S, S, C) pooled features, dtype of ``features``.
    """
    _check_args(output_size, sampling_ratio, pool, enlarge)
    _check_features(features, "roi_align_3d")
    _check_rois(rois, "roi_align_3d")
    rois = jnp.asarray(rois, jnp.float32)
    n = rois.shape[0]
    flat = features.reshape(-1, features.shape[-1])
    dims = jnp.broadcast_to(jnp.asarray(features.shape[:3], jnp.int32), (n, 1, 3))
    valid = jnp.broadcast_to(_valid_cells(features.shape[:3], stride, scene_size), (n, 1, 3))
    return _pool_level(flat, rois, dims, jnp.zeros((n, 1), jnp.int32), valid,
                       jnp.float32(stride), int(output_size), int(sampling_ratio), pool,
                       float(enlarge))


def _check_strides(strides, num_levels):
    strides = tuple(float(s) for s in strides)
    if len(strides) != num_levels or num_levels == 0:
        raise ValueError(f"roi_align: need one stride per feature level, found {len(strides)} "
                         f"strides for {num_levels} levels")
    logs = [math.log2(s) if s > 0 else float("nan") for s in strides]
    if any(not (abs(v - round(v)) < 1e-6) for v in logs) or any(
            round(b) - round(a) != 1 for a, b in itertools.pairwise(logs)):
        raise ValueError(f"roi_align: strides must be powers of two doubling per level, fine to "
                         f"coarse, found {strides}")
    return strides, round(logs[0])


def roi_levels(rois, strides: Sequence[float], *, canonical_scale: float = CANONICAL_SCALE,
               canonical_level: int = CANONICAL_LEVEL):
    """Pyramid level index (0 = finest) each RoI reads (module doc's rule).

    Args:
      rois: (N, 7) boxes in input voxels (un-enlarged).
      strides: per-level strides, powers of two doubling per level (e.g. 4, 8, 16, 32).

    Returns:
      (N,) int32 in [0, len(strides)).
    """
    strides, log_first = _check_strides(strides, len(strides))
    rois = jnp.asarray(rois, jnp.float32)
    size = jnp.cbrt(jnp.maximum(cv.box_volume(rois), 1e-12))
    k = jnp.floor(canonical_level + jnp.log2(size / canonical_scale) + 1e-6)
    return jnp.clip(k - log_first, 0, len(strides) - 1).astype(jnp.int32)


def multilevel_roi_align(features: Sequence, rois, strides: Sequence[float], *,
                         level_mode: str = "size", output_size: int = 3, sampling_ratio: int = 2,
                         pool: str = "max", enlarge: float = DEFAULT_ENLARGE, scene_size=None,
                         canonical_scale: float = CANONICAL_SCALE,
                         canonical_level: int = CANONICAL_LEVEL):
    """Rotated RoI align on a feature pyramid of one scene.

    Args:
      features: list of (W_l, L_l, H_l, C) levels, fine to coarse, same C.
      rois: (N, 7) boxes in input voxels.
      strides: per-level strides (see `roi_levels`).
      level_mode: ``"size"`` (each RoI reads the level `roi_levels` picks, one gather per
        sample from all levels flattened together) or ``"all"`` (every level, concatenated on
        channels fine to coarse).
      Others: as `roi_align_3d`; canonical_scale / canonical_level: see `roi_levels`.

    Returns:
      (N, S, S, S, C) for ``"size"``, (N, S, S, S, L * C) for ``"all"``.
    """
    _check_args(output_size, sampling_ratio, pool, enlarge)
    if level_mode not in LEVEL_MODES:
        raise ValueError(f"multilevel_roi_align: level_mode must be one of {LEVEL_MODES}, found "
                         f"{level_mode!r}")
    for i, f in enumerate(features):
        _check_features(f, f"multilevel_roi_align: level {i}")
        if f.shape[-1] != features[0].shape[-1]:
            raise ValueError(f"multilevel_roi_align: level {i} has {f.shape[-1]} channels, level 0 "
                             f"has {features[0].shape[-1]}")
    _check_rois(rois, "multilevel_roi_align")
    strides, _ = _check_strides(strides, len(features))
    kw = {"output_size": output_size, "sampling_ratio": sampling_ratio, "pool": pool,
          "enlarge": enlarge, "scene_size": scene_size}
    if level_mode == "all":
        return jnp.concatenate([roi_align_3d(f, rois, s, **kw) for f, s in zip(features, strides)],
                               axis=-1)
    rois = jnp.asarray(rois, jnp.float32)
    level = roi_levels(rois, strides, canonical_scale=canonical_scale,
                       canonical_level=canonical_level)
    shapes = np.array([f.shape[:3] for f in features], np.int32)  # (L, 3)
    starts = np.concatenate([[0], np.cumsum(np.prod(shapes, axis=1))[:-1]]).astype(np.int32)
    flat = jnp.concatenate([f.reshape(-1, f.shape[-1]) for f in features], axis=0)
    valid = jnp.stack([_valid_cells(f.shape[:3], s, scene_size) for f, s in zip(features, strides)])
    dims = jnp.asarray(shapes)[level][:, None, :]
    cells = valid[level][:, None, :]
    offset = jnp.asarray(starts)[level][:, None]
    stride = jnp.asarray(strides, jnp.float32)[level][:, None, None]
    return _pool_level(flat, rois, dims, offset, cells, stride, int(output_size),
                       int(sampling_ratio), pool, float(enlarge))
