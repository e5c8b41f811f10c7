"""Independent float64 oracles for box geometry tests (shapely polygons, plain numpy)."""

import numpy as np
import shapely
from shapely.geometry import MultiPoint, Polygon


def bev_corners64(box):
    """(7,) box -> (4, 2) float64 BEV corners, CCW (same convention as the package)."""
    x, y, _, w, l, _, t = np.asarray(box, np.float64)
    c, s = np.cos(t), np.sin(t)
    local = np.array([[-w, -l], [w, -l], [w, l], [-w, l]]) / 2
    return np.stack([x + local[:, 0] * c - local[:, 1] * s, y + local[:, 0] * s + local[:, 1] * c], 1)


def z_overlap64(a, b):
    lo = max(a[2] - a[5] / 2, b[2] - b[5] / 2)
    hi = min(a[2] + a[5] / 2, b[2] + b[5] / 2)
    return max(hi - lo, 0.0)


def iou3d_shapely(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    inter = Polygon(bev_corners64(a)).intersection(Polygon(bev_corners64(b))).area * z_overlap64(a, b)
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return inter / union if union > 0 else 0.0


def enclosing_rect64(a, b):
    """Sides of the minimum-area rectangle enclosing both BEV boxes (shapely)."""
    pts = np.concatenate([bev_corners64(a), bev_corners64(b)])
    rect = MultiPoint([tuple(p) for p in pts]).minimum_rotated_rectangle
    if rect.geom_type != "Polygon":  # degenerate: a segment or a point
        return float(rect.length), 0.0
    xy = np.asarray(rect.exterior.coords)[:3]
    return float(np.linalg.norm(xy[1] - xy[0])), float(np.linalg.norm(xy[2] - xy[1]))


def z_extent64(a, b):
    return max(a[2] + a[5] / 2, b[2] + b[5] / 2) - min(a[2] - a[5] / 2, b[2] - b[5] / 2)


def giou3d_shapely(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    inter = Polygon(bev_corners64(a)).intersection(Polygon(bev_corners64(b))).area * z_overlap64(a, b)
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    s1, s2 = enclosing_rect64(a, b)
    enc = s1 * s2 * z_extent64(a, b)
    return inter / union - (enc - union) / enc


def diou3d_shapely(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    s1, s2 = enclosing_rect64(a, b)
    diag2 = s1**2 + s2**2 + z_extent64(a, b) ** 2
    return iou3d_shapely(a, b) - np.sum((a[:3] - b[:3]) ** 2) / diag2


def greedy_nms64(iou, scores, threshold, groups=None):
    """Textbook greedy NMS on a float64 IoU matrix; ties by lower index."""
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    groups = np.zeros(len(scores), int) if groups is None else np.asarray(groups)
    removed = np.zeros(len(scores), bool)
    keep = []
    for i in order:
        if removed[i] or not np.isfinite(scores[i]):
            continue
        keep.append(int(i))
        removed |= (iou[i] > threshold) & (groups == groups[i])
    return keep


def random_boxes(rng, n, extent=20.0, size=(0.5, 10.0)):
    """(n, 7) float64 boxes with centres in [0, extent]^3 and sizes in `size`."""
    return np.concatenate(
        [rng.uniform(0, extent, (n, 3)), rng.uniform(*size, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], 1
    )


def near_pairs(rng, n):
    """(n, 7) x (n, 7) pairs that mostly overlap: b is a perturbed copy of a."""
    a = random_boxes(rng, n)
    b = a + np.concatenate([rng.normal(0, 2, (n, 3)), rng.normal(0, 1.5, (n, 3)), rng.normal(0, 1, (n, 1))], 1)
    b[:, 3:6] = np.abs(b[:, 3:6]) + 0.05
    return a, b


__all__ = ["Polygon", "shapely"]


def same_physical_boxes(a, b, tol):
    """True when (N, 7) boxes a and b describe the same cuboids (float64 numpy oracle, blind to
    the (w, l, theta) symmetries): equal z-ranges and the same 4 BEV corners in any order."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)

    def corners(x):
        c, s = np.cos(x[:, 6]), np.sin(x[:, 6])
        sx = np.array([-1, 1, 1, -1]) * 0.5
        sy = np.array([-1, -1, 1, 1]) * 0.5
        px = x[:, :1] + c[:, None] * sx * x[:, 3:4] - s[:, None] * sy * x[:, 4:5]
        py = x[:, 1:2] + s[:, None] * sx * x[:, 3:4] + c[:, None] * sy * x[:, 4:5]
        return np.stack([px, py], -1)

    dist = np.linalg.norm(corners(a)[:, :, None] - corners(b)[:, None], axis=-1).min(-1)
    scale = np.maximum(np.abs(b[:, 3:6]).max(-1), 1.0)
    z_ok = np.allclose(a[:, [2, 5]], b[:, [2, 5]], atol=tol * scale.max())
    return bool(z_ok and np.all(dist.max(-1) <= tol * scale))
