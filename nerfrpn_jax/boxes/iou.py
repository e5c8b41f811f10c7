"""Rotated 3D IoU (and GIoU, DIoU) of yawed boxes, and axis-aligned 3D IoU, in plain jnp.

3D IoU = BEV intersection area x z-overlap / (V_a + V_b - intersection). The BEV
intersection of two rectangles is computed exactly, without sorting vertices, by Green's
theorem: the boundary of A n B is made of the parts of A's edges that lie inside B and the
parts of B's edges that lie inside A, so

    area(A n B) = 1/2 * sum over those edge parts (p -> q) of cross(p, q).

Each edge is clipped against the other rectangle's four half-planes (Cyrus-Beck), which is a
fixed 4 x 4 set of scalar operations per pair: static shapes, no host loops, jit/vmap-able.
Robustness rules, all exact in the generic case:

* Coordinates are taken relative to A's centre, so float32 products stay small.
* Where an edge of A crosses an edge of B, both clipped edges end at the *same* computed
  crossing point, so the boundary closes exactly even for nearly parallel edges.
* Exactly (to 1e-5 relative) parallel edges use a signed-distance test; an edge of B lying on
  an edge of A with the same direction is counted once (A's copy), opposite-direction
  overlaps cancel (touching boxes have zero area).
* Every division has a guarded denominator, so values and gradients are finite everywhere,
  including identical, touching, contained and zero-size boxes.

Units: any consistent frame (voxels for detection). Boxes follow `convention`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.boxes import convention as cv

_PARALLEL_TOL = 1e-5  # |sin(angle)| under which two edges count as parallel
_ON_LINE_TOL = 1e-5  # distance, relative to the pair's largest side, that counts as "on the line"
_ROW_CHUNK = 256  # rows of the pairwise matrix computed per step (bounds memory)
_SIGN_W = np.array([-1.0, 1.0, 1.0, -1.0], np.float32)  # CCW corner signs in the local frame
_SIGN_L = np.array([-1.0, -1.0, 1.0, 1.0], np.float32)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _corner_offsets(boxes):
    """BEV corners relative to each box's own centre, CCW: (x, y), each (4, ...).

    Computed once per box (the trigonometry), then combined per pair. The corner axis
    leads so that the big batch axis stays the minor, vectorised one."""
    c, s = jnp.cos(boxes[..., cv.THETA]), jnp.sin(boxes[..., cv.THETA])
    shape = (4,) + (1,) * (boxes.ndim - 1)
    hw = 0.5 * boxes[..., cv.W] * _SIGN_W.reshape(shape)
    hl = 0.5 * boxes[..., cv.L] * _SIGN_L.reshape(shape)
    return hw * c - hl * s, hw * s + hl * c


def _to_batch(x, ndim):
    """(4, *s) -> (4, 1, ..., 1, *s) with `ndim` batch axes, for broadcasting."""
    return x.reshape((x.shape[0],) + (1,) * (ndim - (x.ndim - 1)) + x.shape[1:])


def _pair_terms(px, py, dx, dy, qx, qy, ex, ey, on_line2):
    """Clipping terms of A's edge p + t d against B's edge q + u e (any broadcast shapes).

    Returns (t, u, cx, cy, enter, leave, out_a, out_b): the crossing point (cx, cy) of the
    two edge lines, its parameters t on A's edge and u on B's edge, whether B's half-plane
    bounds A's edge from below (enter) or above (leave) (B's edge sees A's plane the other
    way round), and whether the edges are parallel with A's edge outside B's plane (out_a) or
    B's edge outside A's plane (out_b). A's copy of a shared edge counts; B's does not.
    """
    pqx, pqy = px - qx, py - qy
    s_a = _cross(ex, ey, pqx, pqy)  # p against B's plane (>= 0 inside)
    s_b = -_cross(dx, dy, pqx, pqy)  # q against A's plane
    slope = _cross(ex, ey, dx, dy)
    dd = dx * dx + dy * dy
    ee = ex * ex + ey * ey
    parallel = slope * slope <= (_PARALLEL_TOL**2) * ee * dd
    t = -s_a / jnp.where(parallel, 1.0, slope)
    cx, cy = px + t * dx, py + t * dy  # shared by both clipped edges
    u = ((cx - qx) * ex + (cy - qy) * ey) / jnp.where(ee > 0, ee, 1.0)
    inside_a = (s_a >= 0) | (s_a * s_a <= on_line2 * ee)
    on_b_line = s_b * s_b <= on_line2 * dd
    same_dir = dx * ex + dy * ey > 0
    inside_b = jnp.where(same_dir, (s_b > 0) & ~on_b_line, (s_b >= 0) | on_b_line)
    enter, leave = ~parallel & (slope > 0), ~parallel & (slope < 0)
    return t, u, cx, cy, enter, leave, parallel & ~inside_a, parallel & ~inside_b


class _Clip:
    """Running Cyrus-Beck state of one batch of edges p + t d, t in [0, 1]."""

    def __init__(self, px, py, dx, dy):
        self.t_lo, self.t_hi = jnp.zeros_like(px), jnp.ones_like(px)
        self.first = (px, py)
        self.last = (px + dx, py + dy)
        self.empty = jnp.zeros(px.shape, bool)

    def update(self, t, cx, cy, lower, upper, outside):
        take_lo = lower & (t > self.t_lo)
        take_hi = upper & (t < self.t_hi)
        self.t_lo = jnp.where(take_lo, t, self.t_lo)
        self.t_hi = jnp.where(take_hi, t, self.t_hi)
        self.first = tuple(jnp.where(take_lo, c, f) for c, f in zip((cx, cy), self.first))
        self.last = tuple(jnp.where(take_hi, c, f) for c, f in zip((cx, cy), self.last))
        self.empty = self.empty | outside

    def twice_area(self):
        """cross(first, last) of the clipped edge, 0 where nothing is left."""
        keep = ~self.empty & (self.t_hi > self.t_lo)
        return jnp.where(keep, _cross(*self.first, *self.last), 0.0)


def _relative_corners(a, b, offsets_a, offsets_b):
    """Both boxes' corners relative to A's centre: ax, ay, bx, by, each (4, *batch)."""
    batch = jnp.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    nd = len(batch)
    oax, oay = _corner_offsets(a) if offsets_a is None else offsets_a
    obx, oby = _corner_offsets(b) if offsets_b is None else offsets_b
    ax, ay = _to_batch(oax, nd), _to_batch(oay, nd)
    bx = _to_batch(obx, nd) + (b[..., cv.X] - a[..., cv.X])
    by = _to_batch(oby, nd) + (b[..., cv.Y] - a[..., cv.Y])
    return tuple(jnp.broadcast_to(v, (4,) + batch) for v in (ax, ay, bx, by))


def _finish_area(twice, a, b):
    area_a = a[..., cv.W] * a[..., cv.L]
    area_b = b[..., cv.W] * b[..., cv.L]
    area = jnp.clip(0.5 * twice, 0.0, jnp.minimum(area_a, area_b))
    return jnp.where((area_a > 0) & (area_b > 0), area, 0.0)


def _on_line2(a, b):
    scale = jnp.maximum(
        jnp.maximum(a[..., cv.W], a[..., cv.L]), jnp.maximum(b[..., cv.W], b[..., cv.L])
    )
    return (_ON_LINE_TOL * scale) ** 2


def _area_unrolled(a, b, offsets_a, offsets_b):
    """The 16 edge pairs written out on (*batch) arrays: XLA fuses it into one fast loop."""
    ax, ay, bx, by = _relative_corners(a, b, offsets_a, offsets_b)
    on_line2 = _on_line2(a, b)
    edges_a = [(ax[i], ay[i], ax[(i + 1) % 4] - ax[i], ay[(i + 1) % 4] - ay[i]) for i in range(4)]
    edges_b = [(bx[k], by[k], bx[(k + 1) % 4] - bx[k], by[(k + 1) % 4] - by[k]) for k in range(4)]
    clip_a = [_Clip(*e) for e in edges_a]
    clip_b = [_Clip(*e) for e in edges_b]
    for i, ea in enumerate(edges_a):
        for k, eb in enumerate(edges_b):
            t, u, cx, cy, enter, leave, out_a, out_b = _pair_terms(*ea, *eb, on_line2)
            clip_a[i].update(t, cx, cy, enter, leave, out_a)
            clip_b[k].update(u, cx, cy, leave, enter, out_b)
    return _finish_area(sum(c.twice_area() for c in clip_a + clip_b), a, b)


def _area_arrays(a, b, offsets_a, offsets_b):
    """The same formula on (4[i], 4[k], *batch) arrays: its derivative compiles quickly."""
    ax, ay, bx, by = _relative_corners(a, b, offsets_a, offsets_b)
    edge = lambda x, y: (x, y, jnp.roll(x, -1, 0) - x, jnp.roll(y, -1, 0) - y)
    ea, eb = edge(ax, ay), edge(bx, by)
    t, u, cx, cy, enter, leave, out_a, out_b = _pair_terms(
        *(v[:, None] for v in ea), *(v[None] for v in eb), _on_line2(a, b)
    )
    clip_a, clip_b = _Clip(*ea), _Clip(*eb)
    for k in range(4):  # A's edges against B's planes, B's edges against A's planes
        clip_a.update(t[:, k], cx[:, k], cy[:, k], enter[:, k], leave[:, k], out_a[:, k])
        clip_b.update(u[k], cx[k], cy[k], leave[k], enter[k], out_b[k])
    return _finish_area(jnp.sum(clip_a.twice_area(), 0) + jnp.sum(clip_b.twice_area(), 0), a, b)


@jax.custom_jvp
def _bev_intersection_area(a, b, offsets_a=None, offsets_b=None):
    """Exact BEV intersection area of broadcastable (..., 7) boxes -> (...).

    offsets_a / offsets_b: optional precomputed `_corner_offsets` of a and b. Values come
    from the unrolled form; derivatives from the array form (same formula).
    """
    return _area_unrolled(a, b, offsets_a, offsets_b)


@_bev_intersection_area.defjvp
def _bev_intersection_area_jvp(primals, tangents):
    return jax.jvp(_area_arrays, primals, tangents)


def _z_overlap(a, b):
    lo = jnp.maximum(a[..., cv.Z] - 0.5 * a[..., cv.H], b[..., cv.Z] - 0.5 * b[..., cv.H])
    hi = jnp.minimum(a[..., cv.Z] + 0.5 * a[..., cv.H], b[..., cv.Z] + 0.5 * b[..., cv.H])
    return jnp.maximum(hi - lo, 0.0)


def _safe_div(num, den):
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _iou_from_offsets(a, b, offsets_a, offsets_b):
    """3D IoU of broadcastable (..., 7) boxes whose `_corner_offsets` are precomputed."""
    inter = _bev_intersection_area(a, b, offsets_a, offsets_b) * _z_overlap(a, b)
    return jnp.clip(_safe_div(inter, cv.box_volume(a) + cv.box_volume(b) - inter), 0.0, 1.0)


def rotated_overlap_3d(a, b):
    """Intersection and union volumes of broadcastable (..., 7) boxes.

    Returns:
      (intersection, union), each (...), in cubed units of the box frame. Differentiable with
      finite gradients everywhere. No input validation (use inside jit / losses).
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    dtype = jnp.result_type(a.dtype, b.dtype, jnp.float32)
    a, b = a.astype(dtype), b.astype(dtype)
    inter = _bev_intersection_area(a, b) * _z_overlap(a, b)
    union = cv.box_volume(a) + cv.box_volume(b) - inter
    return inter, union


def rotated_iou_3d_elementwise(a, b):
    """3D IoU of broadcastable (..., 7) box arrays -> (...) in [0, 1]; 0 where both are empty."""
    inter, union = rotated_overlap_3d(a, b)
    return jnp.clip(_safe_div(inter, union), 0.0, 1.0)


def _enclosing_rectangle(a, b):
    """Smallest-area rectangle (any yaw) enclosing both BEV boxes -> (side_1, side_2), (...).

    Its orientation is that of an edge of the convex hull of the 8 corners (Freeman-Shapira),
    so the candidates are one edge of each box and the 16 corner-to-corner bridges.
    """
    batch = jnp.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    nd = len(batch)
    oax, oay = _corner_offsets(a)
    obx, oby = _corner_offsets(b)
    ax, ay = _to_batch(oax, nd), _to_batch(oay, nd)
    bx = _to_batch(obx, nd) + (b[..., cv.X] - a[..., cv.X])
    by = _to_batch(oby, nd) + (b[..., cv.Y] - a[..., cv.Y])
    ax, ay, bx, by = (jnp.broadcast_to(v, (4,) + batch) for v in (ax, ay, bx, by))
    px, py = jnp.concatenate([ax, bx], 0), jnp.concatenate([ay, by], 0)  # (8, ...)
    vx = (bx[None] - ax[:, None]).reshape((16,) + batch)
    vy = (by[None] - ay[:, None]).reshape((16,) + batch)
    n2 = vx * vx + vy * vy
    ok = n2 > 1e-12
    inv = jax.lax.rsqrt(jnp.where(ok, n2, 1.0))
    yaw = lambda box: jnp.broadcast_to(box[..., cv.THETA], batch)[None]
    theta = jnp.concatenate([yaw(a), yaw(b)], 0)
    ux = jnp.concatenate([jnp.cos(theta), vx * inv], 0)  # (18, ...) unit directions
    uy = jnp.concatenate([jnp.sin(theta), vy * inv], 0)
    ok = jnp.concatenate([jnp.ones((2,) + batch, bool), ok], 0)
    along = ux[:, None] * px[None] + uy[:, None] * py[None]  # (18, 8, ...)
    across = ux[:, None] * py[None] - uy[:, None] * px[None]
    side_1 = jnp.max(along, 1) - jnp.min(along, 1)
    side_2 = jnp.max(across, 1) - jnp.min(across, 1)
    area = jnp.where(ok, side_1 * side_2, jnp.inf)
    best = jnp.argmin(area, 0)
    pick = lambda v: jnp.take_along_axis(v, best[None], 0)[0]
    return pick(side_1), pick(side_2)


def _z_extent(a, b):
    lo = jnp.minimum(a[..., cv.Z] - 0.5 * a[..., cv.H], b[..., cv.Z] - 0.5 * b[..., cv.H])
    hi = jnp.maximum(a[..., cv.Z] + 0.5 * a[..., cv.H], b[..., cv.Z] + 0.5 * b[..., cv.H])
    return hi - lo


def rotated_giou_3d(a, b):
    """Generalised 3D IoU of broadcastable (..., 7) boxes -> (...) in [-1, 1].

    GIoU = IoU - (C - U) / C, with C the volume of the smallest enclosing yawed box: the
    minimum-area enclosing BEV rectangle times the joint z-range.
    """
    a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    inter, union = rotated_overlap_3d(a, b)
    side_1, side_2 = _enclosing_rectangle(a, b)
    enclosing = side_1 * side_2 * _z_extent(a, b)
    return _safe_div(inter, union) - _safe_div(enclosing - union, enclosing)


def rotated_diou_3d(a, b):
    """Distance-IoU of broadcastable (..., 7) boxes -> (...) in [-1, 1].

    DIoU = IoU - d^2 / c^2, d the 3D centre distance, c the diagonal of the smallest
    enclosing yawed box (minimum-area BEV rectangle x joint z-range).
    """
    a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    iou = rotated_iou_3d_elementwise(a, b)
    side_1, side_2 = _enclosing_rectangle(a, b)
    diag2 = side_1**2 + side_2**2 + _z_extent(a, b) ** 2
    dist2 = jnp.sum((a[..., :3] - b[..., :3]) ** 2, axis=-1)
    return iou - _safe_div(dist2, diag2)


def _pairwise(fn, a, b, chunk):
    """Applies an elementwise fn to all (N, M) pairs, `chunk` rows at a time."""
    n = a.shape[0]
    if n <= chunk:
        return fn(a[:, None, :], b[None, :, :])
    pad = (-n) % chunk
    a_pad = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)
    blocks = a_pad.reshape((-1, chunk) + a.shape[1:])
    out = jax.lax.map(lambda blk: fn(blk[:, None, :], b[None, :, :]), blocks)
    return out.reshape((-1,) + out.shape[2:])[:n]


@jax.jit
def _rotated_iou_matrix(a, b):
    return _pairwise(rotated_iou_3d_elementwise, a, b, _ROW_CHUNK)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_pairwise(a, b, dim, names):
    if _is_concrete(a):
        a = cv.validate_boxes(a, names[0], dim)
    if _is_concrete(b):
        b = cv.validate_boxes(b, names[1], dim)
    for x, name in zip((a, b), names):
        if jnp.ndim(x) != 2:
            raise ValueError(f"{name}: expected shape (N, {dim}), found {jnp.shape(x)}")
    return jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)


def rotated_iou_3d(boxes_a, boxes_b):
    """Pairwise 3D IoU of yawed boxes.

    Args:
      boxes_a: (N, 7) boxes (x, y, z, w, l, h, theta), any consistent units.
      boxes_b: (M, 7) boxes in the same units.

    Returns:
      (N, M) float32 IoU in [0, 1].

    Raises:
      ValueError: (for concrete inputs, checked before compilation) wrong shape,
        non-finite values or negative sizes, naming the offending box.
    """
    a, b = _check_pairwise(boxes_a, boxes_b, cv.BOX_DIM, ("boxes_a", "boxes_b"))
    if a.shape[0] == 0 or b.shape[0] == 0:
        return jnp.zeros((a.shape[0], b.shape[0]), jnp.float32)
    return _rotated_iou_matrix(a, b)


def aligned_iou_3d_elementwise(a, b):
    """IoU of broadcastable (..., 6) axis-aligned boxes (xmin, ymin, zmin, xmax, ymax, zmax)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    lo = jnp.maximum(a[..., :3], b[..., :3])
    hi = jnp.minimum(a[..., 3:], b[..., 3:])
    inter = jnp.prod(jnp.maximum(hi - lo, 0.0), axis=-1)
    vol_a = jnp.prod(a[..., 3:] - a[..., :3], axis=-1)
    vol_b = jnp.prod(b[..., 3:] - b[..., :3], axis=-1)
    return _safe_div(inter, vol_a + vol_b - inter)


def aligned_iou_3d(aabb_a, aabb_b):
    """Pairwise IoU of axis-aligned boxes: (N, 6) x (M, 6) -> (N, M), same units.

    Boxes are (xmin, ymin, zmin, xmax, ymax, zmax); see `convention.axis_aligned_hull`.
    """
    a, b = _check_pairwise(aabb_a, aabb_b, cv.AABB_DIM, ("aabb_a", "aabb_b"))
    return aligned_iou_3d_elementwise(a[:, None, :], b[None, :, :])
