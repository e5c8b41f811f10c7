"""The one box convention of nerfrpn-jax, and conversions between box forms and frames.

A box is a length-7 vector ``(x, y, z, w, l, h, theta)``:

* ``(x, y, z)`` is the box centre (not the bottom centre as in mmdetection3d).
* ``w, l, h`` are the full side lengths along the box's local x, y and z axes.
* ``theta`` is the yaw about +z, counter-clockwise seen from above, in radians; the local
  x axis (the ``w`` side) points along ``(cos theta, sin theta)``, local y along
  ``(-sin theta, cos theta)``; local z is world z (boxes never pitch or roll).

Units are those of the caller's frame: VOXELS of the grid for everything the detector
sees (the released NeRF-RPN ``obb/*.npy`` files are in voxels), or metres in the world
frame. `GridFrame` converts between the two. Axis order is always (x, y, z) = (W, L, H),
z up, matching ``rgbsigma`` grids of shape (W, L, H, C).

The same physical box has several parameterisations: ``theta + pi`` is the same box, and
``(w, l, theta)`` equals ``(l, w, theta + pi/2)``. `canonicalize_boxes` picks one:
``w >= l`` and ``theta`` in ``[-pi/2, pi/2)``.

Every function accepts any leading batch shape ``(...)``. Like scenic's box utilities, the
functions work on numpy and jnp alike: numpy in gives numpy out (host code, no compilation,
float64 kept), jax arrays or tracers give jnp (jit- and vmap-able). `validate_boxes` is the
host-side gate for public entry points.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

BOX_DIM = 7
X, Y, Z, W, L, H, THETA = range(BOX_DIM)
AABB_DIM = 6  # (xmin, ymin, zmin, xmax, ymax, zmax)

# Local-frame BEV corner signs, counter-clockwise: (-,-), (+,-), (+,+), (-,+).
_BEV_SIGNS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], np.float32)


def array_module(*arrays):
    """jnp if any argument is a jax array or tracer, else numpy."""
    return jnp if any(isinstance(a, (jax.Array, jax.core.Tracer)) for a in arrays) else np


def validate_boxes(boxes, name: str = "boxes", dim: int = BOX_DIM) -> np.ndarray:
    """Checks boxes on the host and returns them as a float numpy array.

    Args:
      boxes: array-like of shape (..., dim).
      name: how the error messages call the argument.
      dim: expected trailing size (7 for oriented boxes, 6 for axis-aligned ones).

    Raises:
      ValueError: wrong trailing dimension, a non-finite value, or a negative size
        (w, l, h for oriented boxes; max < min for axis-aligned ones), naming the
        first offending box index.
    """
    arr = np.asarray(boxes)
    if arr.ndim == 0 or arr.shape[-1] != dim:
        raise ValueError(f"{name}: expected shape (..., {dim}), found {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"{name}: expected real numbers, found dtype {arr.dtype}")
    arr = arr.astype(np.float32) if not np.issubdtype(arr.dtype, np.floating) else arr
    bad = ~np.isfinite(arr).all(axis=-1)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}: non-finite value in box {_fmt_index(idx)}: {arr[idx]}")
    if dim == BOX_DIM:
        negative = (arr[..., W:THETA] < 0).any(axis=-1)
        what = "negative size (w, l, h)"
    else:
        negative = (arr[..., 3:] < arr[..., :3]).any(axis=-1)
        what = "max < min"
    if negative.any():
        idx = tuple(int(i) for i in np.argwhere(negative)[0])
        raise ValueError(f"{name}: {what} in box {_fmt_index(idx)}: {arr[idx]}")
    return arr


def _fmt_index(idx: tuple[int, ...]) -> str:
    return str(idx[0]) if len(idx) == 1 else str(idx)


def wrap_angle(theta, period: float = np.pi, start: float = -np.pi / 2):
    """Wraps angles into ``[start, start + period)`` (radians)."""
    xp = array_module(theta)
    theta = xp.asarray(theta)
    return theta - xp.floor((theta - start) / period) * period


def yaw_from_axis(theta):
    """(...) radians in [0, pi/4]: how far a yaw is from the nearest axis direction (a box is
    itself turned by pi/2 with w and l swapped, so yaws count modulo pi/2). numpy or jnp."""
    quarter = np.pi / 2
    return abs((theta + quarter / 2) % quarter - quarter / 2)


def canonicalize_boxes(boxes):
    """Returns the canonical parameterisation: ``w >= l`` and theta in [-pi/2, pi/2).

    Swaps (w, l) and adds pi/2 to theta where l > w, then wraps theta modulo pi.
    Shapes: (..., 7) -> (..., 7), same units.
    """
    xp = array_module(boxes)
    boxes = xp.asarray(boxes)
    w, l = boxes[..., W], boxes[..., L]
    swap = l > w
    theta = boxes[..., THETA] + xp.where(swap, np.pi / 2, 0.0)
    return xp.concatenate(
        [
            boxes[..., :W],
            xp.where(swap, l, w)[..., None],
            xp.where(swap, w, l)[..., None],
            boxes[..., H:THETA],
            wrap_angle(theta)[..., None],
        ],
        axis=-1,
    )


def nearest_parameterisation(boxes, ref_theta):
    """The same boxes re-parameterised with the yaw nearest ``ref_theta``.

    Of the equivalent forms ``(w, l, theta + k pi)`` and ``(l, w, theta + pi/2 + k pi)``, the
    one with ``theta - ref_theta`` in ``[-pi/4, pi/4)``: theta moves by the multiple of pi/2
    that brings it there, and w and l swap where that multiple is odd. Used to compare or
    average boxes in one form (second-stage deltas, box fusion). numpy or jnp.

    Shapes: boxes (..., 7), ref_theta (...) radians -> (..., 7), same units.
    """
    xp = array_module(boxes, ref_theta)
    boxes = xp.asarray(boxes)
    diff = boxes[..., THETA] - ref_theta
    k = xp.floor((diff + np.pi / 4) / (np.pi / 2))
    odd = xp.mod(k, 2) == 1
    w = xp.where(odd, boxes[..., L], boxes[..., W])
    l = xp.where(odd, boxes[..., W], boxes[..., L])
    theta = ref_theta + diff - k * (np.pi / 2)
    return xp.concatenate([boxes[..., :W], w[..., None], l[..., None],
                           boxes[..., H:THETA], theta[..., None]], axis=-1)


def box_corners_bev(boxes):
    """BEV (top-down) corners, counter-clockwise. (..., 7) -> (..., 4, 2), same units."""
    xp = array_module(boxes)
    boxes = xp.asarray(boxes)
    c, s = xp.cos(boxes[..., THETA]), xp.sin(boxes[..., THETA])
    half_w = 0.5 * boxes[..., W, None] * _BEV_SIGNS[:, 0]  # (..., 4)
    half_l = 0.5 * boxes[..., L, None] * _BEV_SIGNS[:, 1]
    x = boxes[..., X, None] + c[..., None] * half_w - s[..., None] * half_l
    y = boxes[..., Y, None] + s[..., None] * half_w + c[..., None] * half_l
    return xp.stack([x, y], axis=-1)


def box_corners(boxes):
    """3D corners. (..., 7) -> (..., 8, 3): the 4 bottom corners (z - h/2) counter-
    clockwise as in `box_corners_bev`, then the 4 top corners in the same order."""
    xp = array_module(boxes)
    boxes = xp.asarray(boxes)
    bev = box_corners_bev(boxes)
    z0 = boxes[..., Z] - 0.5 * boxes[..., H]
    z1 = boxes[..., Z] + 0.5 * boxes[..., H]
    bottom = xp.concatenate([bev, xp.broadcast_to(z0[..., None, None], bev.shape[:-1] + (1,))], -1)
    top = xp.concatenate([bev, xp.broadcast_to(z1[..., None, None], bev.shape[:-1] + (1,))], -1)
    return xp.concatenate([bottom, top], axis=-2)


def bev_hull_extent(boxes):
    """Full x and y extents of each box's axis-aligned BEV hull. (..., 7) -> (..., 2)."""
    xp = array_module(boxes)
    boxes = xp.asarray(boxes)
    c, s = xp.abs(xp.cos(boxes[..., THETA])), xp.abs(xp.sin(boxes[..., THETA]))
    w, l = boxes[..., W], boxes[..., L]
    return xp.stack([w * c + l * s, w * s + l * c], axis=-1)


def axis_aligned_hull(boxes):
    """Tight axis-aligned hull (xmin, ymin, zmin, xmax, ymax, zmax). (..., 7) -> (..., 6)."""
    xp = array_module(boxes)
    boxes = xp.asarray(boxes)
    half = 0.5 * xp.concatenate([bev_hull_extent(boxes), boxes[..., H:THETA]], axis=-1)
    return xp.concatenate([boxes[..., :W] - half, boxes[..., :W] + half], axis=-1)


def aabb_to_boxes(aabb):
    """Axis-aligned (xmin, ymin, zmin, xmax, ymax, zmax) -> boxes with theta = 0.
    (..., 6) -> (..., 7)."""
    xp = array_module(aabb)
    aabb = xp.asarray(aabb)
    centre = 0.5 * (aabb[..., :3] + aabb[..., 3:])
    size = aabb[..., 3:] - aabb[..., :3]
    return xp.concatenate([centre, size, xp.zeros_like(size[..., :1])], axis=-1)


def box_volume(boxes):
    """w * l * h. (..., 7) -> (...), in cubed units of the box frame."""
    xp = array_module(boxes)
    boxes = xp.asarray(boxes)
    return boxes[..., W] * boxes[..., L] * boxes[..., H]


@dataclasses.dataclass(frozen=True)
class GridFrame:
    """The world <-> voxel map of a grid of ``resolution`` cells spanning a world box.

    ``voxel = (world - bbox_min) / (bbox_max - bbox_min) * resolution`` (the released
    NeRF-RPN convention): voxel coordinate 0 is the grid's lower face, cell i covers
    [i, i + 1), and its centre is at i + 0.5.

    Attributes:
      bbox_min: (3,) world coordinates (metres) of the grid's lower corner, axes (x, y, z).
      bbox_max: (3,) world coordinates (metres) of the upper corner.
      resolution: (3,) cells along (x, y, z) = (W, L, H).
    """

    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    resolution: tuple[int, int, int]

    # Largest relative difference between x and y voxel sizes for which yawed boxes are
    # converted (sizes use the geometric mean; aspect-preserving grids differ by rounding).
    max_xy_anisotropy = 0.02

    def __post_init__(self):
        lo = np.asarray(self.bbox_min, np.float64).reshape(-1)
        hi = np.asarray(self.bbox_max, np.float64).reshape(-1)
        res = np.asarray(self.resolution).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,) or res.shape != (3,):
            raise ValueError(
                f"GridFrame: bbox_min, bbox_max and resolution must have 3 entries, found "
                f"{lo.shape}, {hi.shape}, {res.shape}"
            )
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (hi <= lo).any():
            raise ValueError(f"GridFrame: need finite bbox_min < bbox_max, found {lo} and {hi}")
        if (res < 1).any() or not np.allclose(res, np.round(res)):
            raise ValueError(f"GridFrame: resolution must be positive integers, found {res}")
        object.__setattr__(self, "bbox_min", tuple(float(v) for v in lo))
        object.__setattr__(self, "bbox_max", tuple(float(v) for v in hi))
        object.__setattr__(self, "resolution", tuple(int(round(v)) for v in res))

    @property
    def voxel_size(self) -> np.ndarray:
        """(3,) metres per voxel along x, y, z."""
        return (np.asarray(self.bbox_max) - np.asarray(self.bbox_min)) / np.asarray(self.resolution)

    def _xy_scale(self) -> float:
        vs = self.voxel_size
        if abs(vs[0] - vs[1]) > self.max_xy_anisotropy * max(vs[0], vs[1]):
            raise ValueError(
                f"GridFrame: x and y voxel sizes differ ({vs[0]:.6g} vs {vs[1]:.6g} m); yawed "
                "boxes cannot be mapped between frames of different x and y scale"
            )
        return float(np.sqrt(vs[0] * vs[1]))

    def world_to_voxel_points(self, points):
        """(..., 3) metres -> (..., 3) voxels."""
        xp = array_module(points)
        points = xp.asarray(points)
        return (points - xp.asarray(self.bbox_min, points.dtype)) / xp.asarray(
            self.voxel_size, points.dtype
        )

    def voxel_to_world_points(self, points):
        """(..., 3) voxels -> (..., 3) metres."""
        xp = array_module(points)
        points = xp.asarray(points)
        return points * xp.asarray(self.voxel_size, points.dtype) + xp.asarray(
            self.bbox_min, points.dtype
        )

    def world_to_voxel_boxes(self, boxes):
        """(..., 7) boxes in metres -> (..., 7) boxes in voxels (theta unchanged)."""
        xp = array_module(boxes)
        boxes = xp.asarray(boxes)
        xy = self._xy_scale()
        scale = xp.asarray([xy, xy, self.voxel_size[2]], boxes.dtype)
        return xp.concatenate(
            [self.world_to_voxel_points(boxes[..., :W]), boxes[..., W:THETA] / scale, boxes[..., THETA:]],
            axis=-1,
        )

    def voxel_to_world_boxes(self, boxes):
        """(..., 7) boxes in voxels -> (..., 7) boxes in metres (theta unchanged)."""
        xp = array_module(boxes)
        boxes = xp.asarray(boxes)
        xy = self._xy_scale()
        scale = xp.asarray([xy, xy, self.voxel_size[2]], boxes.dtype)
        return xp.concatenate(
            [self.voxel_to_world_points(boxes[..., :W]), boxes[..., W:THETA] * scale, boxes[..., THETA:]],
            axis=-1,
        )
