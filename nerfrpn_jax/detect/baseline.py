"""The classical baseline: alpha threshold, room-structure removal, connected components.

`threshold_detect` finds objects without learning, so that every report can say how much
the learned detector adds. On an alpha grid (W, L, H) in voxels, axes (x, y, z), z up:

1. occupancy = alpha > ``alpha_threshold``;
2. room structure (``remove_structure``): a FLOOR (a run of horizontal slices in the lower
   half, each more than ``plane_fraction`` occupied) and a CEILING (the same in the upper
   half) are cleared, then WALL columns (occupied in at least ``wall_fraction`` of the
   slices between floor and ceiling) are cleared. Every furniture piece stands on the floor
   and many touch a wall, so without this step a room is one component. A grid without
   such planes (e.g. objects in free space) is left as it is;
3. optional morphological opening with a ball of ``opening_radius`` voxels (separates
   objects joined by thin bridges, at the cost of thin parts);
4. 26-connected components (`scipy.ndimage.label`); components with fewer than
   ``min_voxels`` voxels are dropped; one whose BEV box covers more than
   ``max_bev_fraction`` of the grid's (W x L) area (objects joined by leftover structure
   such as baseboards) is opened with balls of radius 1, 2, ... ``split_radius`` until its
   pieces are small enough, or dropped;
5. one box per component: the yaw and BEV rectangle from the minimum-area rectangle
   (rotating calipers over the convex hull's edge directions) of the occupied columns'
   centres, grown by ``pad_voxels`` (one voxel: a cell centre is half a voxel inside
   the object on each side); the z-extent from the lowest to the highest occupied voxel
   (cells cover [k, k + 1)). Boxes are canonical (w >= l, theta in [-pi/2, pi/2));
6. score = the component's mass, the sum of alpha over its voxels (voxel^3 units; not a
   probability): bigger, denser objects rank first.

Known weakness: objects that touch (a chair pushed under a desk, books on a shelf) merge
into one component and one box; ``opening_radius`` helps only with thin contacts.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nerfrpn_jax.boxes import BOX_DIM, canonicalize_boxes


@dataclasses.dataclass(frozen=True)
class ThresholdConfig:
    """Options of the threshold baseline (lengths in voxels of the input grid).

    Attributes:
      alpha_threshold: a voxel is occupied when alpha > this.
      remove_structure: clear the floor, ceiling and walls first (see the module doc).
      plane_fraction: a slice belongs to the floor / ceiling when more than this fraction
        of its W x L voxels is occupied.
      wall_fraction: a column is wall when occupied in at least this fraction of the
        slices between floor and ceiling.
      opening_radius: radius of the ball used for binary opening (0: none).
      min_voxels: drop components with fewer voxels.
      max_bev_fraction: a component whose axis-aligned BEV extent covers more than this
        fraction of the grid's W x L area is split by opening, or dropped.
      split_radius: largest ball radius tried when splitting such a component.
      pad_voxels: added to w and l of the rectangle through the column centres.
      extend_to_floor: when a floor was found, every box reaches down to the floor's top
        (furniture stands on the floor; thin legs often fall below the threshold).
    """

    alpha_threshold: float = 0.3
    remove_structure: bool = True
    plane_fraction: float = 0.5
    wall_fraction: float = 0.95
    opening_radius: int = 0
    min_voxels: int = 20
    max_bev_fraction: float = 0.5
    split_radius: int = 2
    pad_voxels: float = 1.0
    extend_to_floor: bool = True

    def __post_init__(self):
        checks = {
            "alpha_threshold": 0.0 <= self.alpha_threshold < 1.0,
            "plane_fraction": 0.0 < self.plane_fraction <= 1.0,
            "wall_fraction": 0.0 < self.wall_fraction <= 1.0,
            "opening_radius": int(self.opening_radius) == self.opening_radius and self.opening_radius >= 0,
            "split_radius": int(self.split_radius) == self.split_radius and self.split_radius >= 0,
            "min_voxels": int(self.min_voxels) == self.min_voxels and self.min_voxels >= 1,
            "max_bev_fraction": 0.0 < self.max_bev_fraction <= 1.0,
            "pad_voxels": self.pad_voxels >= 0.0,
        }
        bad = [f"{name}={getattr(self, name)!r}" for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(
                f"ThresholdConfig: invalid {', '.join(bad)} (alpha_threshold in [0, 1), fractions in "
                "(0, 1], opening_radius, split_radius >= 0 and min_voxels >= 1 integers, pad_voxels >= 0)"
            )


@dataclasses.dataclass(frozen=True)
class ThresholdResult:
    """Output of `threshold_detect` (voxel units of the input grid).

    Attributes:
      boxes: (N, 7) float32 boxes (x, y, z, w, l, h, theta), by descending score.
      scores: (N,) float32 masses (sum of alpha), descending.
      labels: (W, L, H) int32 component index + 1 of every kept voxel (0: none), in the
        order of ``boxes``.
      structure: (W, L, H) bool, the voxels cleared as floor, ceiling or wall.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    structure: np.ndarray

    def score_map(self) -> np.ndarray:
        """(W, L) float32: per column the highest score of a component in it (0: none)."""
        per_label = np.concatenate([[0.0], self.scores]).astype(np.float32)
        return per_label[self.labels].max(axis=2)


def _plane_run(fractions: np.ndarray, threshold: float) -> np.ndarray:
    """Indices of the run of slices (in the given order) starting at the first slice over
    ``threshold`` (empty when no slice is)."""
    over = np.flatnonzero(fractions > threshold)
    if over.size == 0:
        return over
    start = over[0]
    end = start
    while end + 1 < len(fractions) and fractions[end + 1] > threshold:
        end += 1
    return np.arange(start, end + 1)


def structure_mask(occupied: np.ndarray, config: ThresholdConfig) -> tuple[np.ndarray, int | None]:
    """Floor, ceiling and wall voxels of an occupancy grid (module doc, step 2).

    Returns:
      (W, L, H) bool mask, and the index of the first slice above the floor (None when no
      floor was found).
    """
    height = occupied.shape[2]
    fractions = occupied.mean(axis=(0, 1))
    half = height // 2
    floor = _plane_run(fractions[:half], config.plane_fraction)
    ceiling = height - 1 - _plane_run(fractions[half:][::-1], config.plane_fraction)
    mask = np.zeros_like(occupied)
    mask[:, :, floor] = occupied[:, :, floor]
    mask[:, :, ceiling] = occupied[:, :, ceiling]
    z_lo = floor.max() + 1 if floor.size else 0
    # Without a ceiling the walls end below the grid's top: measure up to the top occupied slice.
    z_hi = ceiling.min() if ceiling.size else int(np.flatnonzero(fractions > 0).max(initial=-1)) + 1
    if z_hi > z_lo:
        between = occupied[:, :, z_lo:z_hi]
        wall = between.mean(axis=2) >= config.wall_fraction
        mask[:, :, z_lo:z_hi] |= between & wall[:, :, None]
    return mask, (int(z_lo) if floor.size else None)


def min_area_rectangle(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Minimum-area rectangle enclosing 2D points (rotating calipers on the hull edges).

    The optimal rectangle has a side along an edge of the convex hull, so only the hull
    edges' directions (modulo pi/2) are tried.

    Args:
      points: (P, 2) float points, P >= 1.

    Returns:
      centre (2,), size (2,) = extents along (cos theta, sin theta) and its normal, and
      theta in [0, pi/2) (radians). Collinear or single points give a zero-width side.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    angles = _hull_edge_angles(pts)
    c, s = np.cos(angles), np.sin(angles)
    u = pts[None, :, 0] * c[:, None] + pts[None, :, 1] * s[:, None]  # (E, P)
    v = -pts[None, :, 0] * s[:, None] + pts[None, :, 1] * c[:, None]
    lo_u, hi_u, lo_v, hi_v = u.min(1), u.max(1), v.min(1), v.max(1)
    area = (hi_u - lo_u) * (hi_v - lo_v)
    # Ties (e.g. an axis-aligned square at 0 and pi/2) go to the smallest angle.
    best = int(np.flatnonzero(area <= area.min() * (1 + 1e-9) + 1e-12)[0])
    mu, mv = 0.5 * (lo_u[best] + hi_u[best]), 0.5 * (lo_v[best] + hi_v[best])
    centre = np.array([mu * c[best] - mv * s[best], mu * s[best] + mv * c[best]])
    size = np.array([hi_u[best] - lo_u[best], hi_v[best] - lo_v[best]])
    return centre, size, float(angles[best])


def _hull_edge_angles(pts: np.ndarray) -> np.ndarray:
    """Sorted unique directions in [0, pi/2) of the convex hull's edges (or of the points'
    principal axis when they are collinear)."""
    from scipy.spatial import ConvexHull, QhullError

    centred = pts - pts.mean(axis=0)
    try:
        hull = pts[ConvexHull(pts).vertices]
        edges = np.roll(hull, -1, axis=0) - hull
    except (QhullError, ValueError):  # fewer than 3 points, or all collinear
        if len(pts) < 2 or not np.any(centred):
            return np.zeros(1)
        edges = np.linalg.svd(centred, full_matrices=False)[2][:1]
    angles = np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2)
    angles = np.where(angles > np.pi / 2 - 1e-9, 0.0, angles)
    return np.unique(np.round(angles, 9))


def _ball(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    x, y, z = np.meshgrid(r, r, r, indexing="ij")
    return x * x + y * y + z * z <= radius * radius


def component_box(coords: np.ndarray, pad_voxels: float) -> np.ndarray:
    """(7,) box of one component from its (K, 3) integer voxel indices (module doc, 5)."""
    columns = np.unique(coords[:, :2], axis=0).astype(np.float64) + 0.5
    centre, size, theta = min_area_rectangle(columns)
    z0, z1 = float(coords[:, 2].min()), float(coords[:, 2].max()) + 1.0
    return np.array(
        [centre[0], centre[1], 0.5 * (z0 + z1), size[0] + pad_voxels, size[1] + pad_voxels, z1 - z0, theta]
    )


def _components(occupied: np.ndarray, config: ThresholdConfig) -> list[np.ndarray]:
    """(K_i, 3) voxel indices of each kept component (module doc, steps 3-4).

    A component whose BEV extent is over ``max_bev_fraction`` of the grid is opened with
    balls of radius 1, 2, ..., ``split_radius`` until its pieces are small enough (thin
    bridges such as baseboards or wall remnants break first); what is still too large is
    dropped.
    """
    from scipy import ndimage

    if config.opening_radius > 0:
        occupied = ndimage.binary_opening(occupied, structure=_ball(int(config.opening_radius)))
    max_extent = config.max_bev_fraction * occupied.shape[0] * occupied.shape[1]
    connectivity = np.ones((3, 3, 3), bool)
    kept = []
    pending = [(occupied, 0)]
    while pending:
        mask, radius = pending.pop()
        labels, _ = ndimage.label(mask, structure=connectivity)
        for index, where in enumerate(ndimage.find_objects(labels), start=1):
            if where is None:
                continue
            piece = labels[where] == index
            if piece.sum() < config.min_voxels:
                continue
            offset = np.array([s.start for s in where])
            if (where[0].stop - where[0].start) * (where[1].stop - where[1].start) <= max_extent:
                kept.append(np.argwhere(piece) + offset)
            elif radius < config.split_radius:
                full = np.zeros_like(mask)
                full[where] = piece
                pending.append((ndimage.binary_opening(full, structure=_ball(radius + 1)), radius + 1))
    return kept


def threshold_detect(alpha, config: ThresholdConfig = ThresholdConfig()) -> ThresholdResult:
    """The threshold baseline on one alpha grid (module doc).

    Args:
      alpha: (W, L, H) opacity in [0, 1] (voxel-sized steps), axes (x, y, z), z up.
      config: the options.

    Returns:
      a `ThresholdResult`, boxes in voxels of this grid.

    Raises:
      ValueError: alpha is not a finite 3D array.
    """
    alpha = np.asarray(alpha)
    if alpha.ndim != 3 or 0 in alpha.shape:
        raise ValueError(
            f"threshold_detect: alpha must be a non-empty (W, L, H) grid, found shape {alpha.shape}")
    if not np.issubdtype(alpha.dtype, np.number) or not np.isfinite(alpha).all():
        raise ValueError("threshold_detect: alpha must be finite real numbers")
    alpha = alpha.astype(np.float32, copy=False)
    occupied = alpha > config.alpha_threshold
    structure, floor_top = np.zeros_like(occupied), None
    if config.remove_structure:
        structure, floor_top = structure_mask(occupied, config)
    components = _components(occupied & ~structure, config)
    boxes = np.asarray([component_box(c, config.pad_voxels) for c in components], np.float64)
    boxes = boxes.reshape(-1, BOX_DIM)
    if config.extend_to_floor and floor_top is not None:
        top = boxes[:, 2] + 0.5 * boxes[:, 5]
        bottom = np.minimum(boxes[:, 2] - 0.5 * boxes[:, 5], floor_top)
        boxes[:, 2], boxes[:, 5] = 0.5 * (top + bottom), top - bottom
    scores = np.asarray([alpha[tuple(c.T)].sum(dtype=np.float64) for c in components], np.float64)
    order = np.argsort(-scores, kind="stable")
    labels = np.zeros(alpha.shape, np.int32)
    for rank, i in enumerate(order, start=1):
        labels[tuple(components[i].T)] = rank
    boxes = np.asarray(canonicalize_boxes(boxes[order]), np.float32).reshape(-1, BOX_DIM)
    return ThresholdResult(boxes, scores[order].astype(np.float32), labels, structure)


class ThresholdMethod:
    """`threshold_detect` as a detection method (same interface as
    `nerfrpn_jax.detect.inference.ModelMethod`); works at any voxel scale, so grids are
    never resampled."""

    name = "threshold"
    score_kind = "mass: sum of alpha over the component's voxels (voxels^3, not a probability)"

    def __init__(self, config: ThresholdConfig = ThresholdConfig()):
        self.config = config

    def describe(self) -> dict:
        return {"method": self.name, **dataclasses.asdict(self.config)}

    def detect(self, item):
        """``item``: a `nerfrpn_jax.detect.sources.GridInput` -> `Proposals`."""
        import time

        from nerfrpn_jax.detect.proposals import Heatmap, Proposals

        t0 = time.perf_counter()
        result = threshold_detect(item.alpha, self.config)
        seconds = time.perf_counter() - t0
        top = float(result.scores[0]) if len(result.scores) else 1.0
        heatmap = Heatmap(result.score_map() / top, 1.0, "component mass / best mass")
        info = {**self.describe(), "num_structure_voxels": int(result.structure.sum())}
        return Proposals(result.boxes, result.scores, item.frame, self.name, self.score_kind, heatmap,
                         {"threshold": seconds}, info)

    def detect_field(self, field):
        """Samples the field (`sources.sample_field`), then `detect`."""
        import time

        from nerfrpn_jax.detect.sources import sample_field

        t0 = time.perf_counter()
        item = sample_field(field)
        seconds = time.perf_counter() - t0
        proposals = self.detect(item)
        proposals.timings["sampling"] = seconds
        return item, proposals
