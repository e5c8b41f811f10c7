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

import functools

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import convention as cv

_PARALLEL_TOL = 1e-5  # |sin(angle)| under which two edges count as parallel
_ON_LINE_TOL = 1e-5  # distance, relative to the pair's largest side, that counts as "on the line"
_ROW_CHUNK = 256  # rows of the pairwise matrix computed per step (bounds memory)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _corners_rel(boxes, origin_xy):
    """BEV corners of `boxes` relative to `origin_xy`: list of 4 (x, y) pairs of (...) arrays."""
    c, s = jnp.cos(boxes[..., cv.THETA]), jnp.sin(boxes[..., cv.THETA])
    hw, hl = 0.5 * boxes[..., cv.W], 0.5 * boxes[..., cv.L]
    cx = boxes[..., cv.X] - origin_xy[..., 0]
    cy = boxes[..., cv.Y] - origin_xy[..., 1]
    corners = []
    for sw, sl in ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)):  # CCW
        corners.append((cx + sw * hw * c - sl * hl * s, cy + sw * hw * s + sl * hl * c))
    return corners


def _bev_intersection_area(a, b):
    """Exact BEV intersection area of broadcastable (..., 7) boxes -> (...)."""
    origin = a[..., :2]
    pa = _corners_rel(a, origin)
    pb = _corners_rel(b, origin)
    scale = jnp.maximum(
        jnp.maximum(a[..., cv.W], a[..., cv.L]), jnp.maximum(b[..., cv.W], b[..., cv.L])
    )
    on_line2 = (_ON_LINE_TOL * scale) ** 2
    shape = jnp.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    zeros = jnp.zeros(shape, a.dtype)
    ones = jnp.ones(shape, a.dtype)

    def edge(poly, i):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % 4]
        return x0, y0, x1 - x0, y1 - y0

    # Running clip state per edge: [t_lo, point_lo, t_hi, point_hi, empty].
    state_a = []
    for i in range(4):
        px, py, dx, dy = edge(pa, i)
        state_a.append([zeros, (px + zeros, py + zeros), ones, pa[(i + 1) % 4], zeros > 1])
    state_b = []
    for k in range(4):
        qx, qy, ex, ey = edge(pb, k)
        state_b.append([zeros, (qx + zeros, qy + zeros), ones, pb[(k + 1) % 4], zeros > 1])

    def update(st, t, point, slope, parallel, inside_parallel):
        lower = ~parallel & (slope > 0)  # entering: the crossing bounds t from below
        upper = ~parallel & (slope < 0)
        take_lo = lower & (t > st[0])
        take_hi = upper & (t < st[2])
        st[0] = jnp.where(take_lo, t, st[0])
        st[1] = (jnp.where(take_lo, point[0], st[1][0]), jnp.where(take_lo, point[1], st[1][1]))
        st[2] = jnp.where(take_hi, t, st[2])
        st[3] = (jnp.where(take_hi, point[0], st[3][0]), jnp.where(take_hi, point[1], st[3][1]))
        st[4] = st[4] | (parallel & ~inside_parallel)

    for i in range(4):
        px, py, dx, dy = edge(pa, i)
        dd = dx * dx + dy * dy
        for k in range(4):
            qx, qy, ex, ey = edge(pb, k)
            ee = ex * ex + ey * ey
            # A's edge p + t d against B's half-plane cross(e, . - q) >= 0 (inside = left).
            s_a = _cross(ex, ey, px - qx, py - qy)
            slope_a = _cross(ex, ey, dx, dy)
            # B's edge q + u e against A's half-plane cross(d, . - p) >= 0.
            s_b = _cross(dx, dy, qx - px, qy - py)
            parallel = slope_a * slope_a <= (_PARALLEL_TOL**2) * ee * dd
            safe_slope = jnp.where(parallel, 1.0, slope_a)
            t = -s_a / safe_slope
            cross_pt = (px + t * dx, py + t * dy)  # shared by both clipped edges
            u = ((cross_pt[0] - qx) * ex + (cross_pt[1] - qy) * ey) / jnp.where(ee > 0, ee, 1.0)
            inside_a = (s_a >= 0) | (s_a * s_a <= on_line2 * ee)
            same_dir = dx * ex + dy * ey > 0
            on_b_line = s_b * s_b <= on_line2 * dd
            inside_b = jnp.where(same_dir, (s_b > 0) & ~on_b_line, (s_b >= 0) | on_b_line)
            update(state_a[i], t, cross_pt, slope_a, parallel, inside_a)
            update(state_b[k], u, cross_pt, -slope_a, parallel, inside_b)

    area = zeros
    for st in state_a + state_b:
        valid = ~st[4] & (st[2] > st[0])
        contrib = 0.5 * _cross(st[1][0], st[1][1], st[3][0], st[3][1])
        area = area + jnp.where(valid, contrib, 0.0)
    area_a = a[..., cv.W] * a[..., cv.L]
    area_b = b[..., cv.W] * b[..., cv.L]
    area = jnp.clip(area, 0.0, jnp.minimum(area_a, area_b))
    return jnp.where((area_a > 0) & (area_b > 0), area, 0.0)


def _z_overlap(a, b):
    lo = jnp.maximum(a[..., cv.Z] - 0.5 * a[..., cv.H], b[..., cv.Z] - 0.5 * b[..., cv.H])
    hi = jnp.minimum(a[..., cv.Z] + 0.5 * a[..., cv.H], b[..., cv.Z] + 0.5 * b[..., cv.H])
    return jnp.maximum(hi - lo, 0.0)


def _safe_div(num, den):
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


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
    return _safe_div(inter, union)


def _enclosing_rectangle(a, b):
    """Smallest-area rectangle (any yaw) enclosing both BEV boxes -> (side_1, side_2), (...).

    Its orientation is that of an edge of the convex hull of the 8 corners (Freeman-Shapira),
    so the candidates are one edge of each box and the 16 corner-to-corner bridges.
    """
    origin = a[..., :2]
    pts = _corners_rel(a, origin) + _corners_rel(b, origin)
    dirs = [
        (jnp.cos(a[..., cv.THETA]), jnp.sin(a[..., cv.THETA])),
        (jnp.cos(b[..., cv.THETA]), jnp.sin(b[..., cv.THETA])),
    ]
    valid = [True, True]
    for i in range(4):
        for j in range(4, 8):
            vx, vy = pts[j][0] - pts[i][0], pts[j][1] - pts[i][1]
            n2 = vx * vx + vy * vy
            ok = n2 > 1e-12
            inv = jax.lax.rsqrt(jnp.where(ok, n2, 1.0))
            dirs.append((vx * inv, vy * inv))
            valid.append(ok)
    best_area = best_1 = best_2 = None
    for (ux, uy), ok in zip(dirs, valid):
        along = [px * ux + py * uy for px, py in pts]
        across = [py * ux - px * uy for px, py in pts]
        side_1 = functools.reduce(jnp.maximum, along) - functools.reduce(jnp.minimum, along)
        side_2 = functools.reduce(jnp.maximum, across) - functools.reduce(jnp.minimum, across)
        area = jnp.where(ok, side_1 * side_2, jnp.inf)
        if best_area is None:
            best_area, best_1, best_2 = area, side_1, side_2
        else:
            better = area < best_area
            best_area = jnp.where(better, area, best_area)
            best_1 = jnp.where(better, side_1, best_1)
            best_2 = jnp.where(better, side_2, best_2)
    return best_1, best_2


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
