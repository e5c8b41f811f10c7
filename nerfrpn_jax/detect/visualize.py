"""Pictures and 3D files of proposals.

* `plot_top_down`: PNG of the grid seen from above (mean alpha over z, x right, y up, in
  voxels) with the best proposals as rotated rectangles (colour = rank) and, when given,
  the ground-truth boxes in another colour; two-stage boxes are labelled with their category
  and object probability;
* `plot_heatmap`: PNG of a `Heatmap` (max over z of a per-location score);
* `export_boxes`: the proposals as translucent box meshes in WORLD coordinates (metres):
  ``.ply`` (faces with RGBA colours) or ``.glb`` (boxes, their edges as lines, and, when
  given, the occupied voxel centres as a point cloud), written with trimesh.

matplotlib runs on the Agg backend; every file is written to a temporary name first and
then moved into place.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.boxes import box_corners, box_corners_bev
from nerfrpn_jax.detect.proposals import Heatmap, Proposals

PROPOSAL_CMAP = "autumn"  # rank 0 red ... last yellow
GT_COLOUR = "#00e5ff"
# Triangles of a box from `box_corners` (0-3 bottom CCW, 4-7 top CCW), outward normals.
BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
    np.int64,
)
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]],
    np.int64,
)


def _save_figure(fig, path) -> Path:
    return files.save_figure(fig, path, dpi=110, bbox_inches="tight")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_boxes(ax, boxes, colours, linewidth, linestyle="-"):
    from matplotlib.patches import Polygon

    if len(boxes) == 0:
        return
    for corners, colour in zip(np.asarray(box_corners_bev(np.asarray(boxes, np.float32))), colours):
        ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor=colour, linewidth=linewidth,
                             linestyle=linestyle))


def plot_top_down(
    path,
    alpha: np.ndarray,
    proposals: Proposals,
    *,
    gt_boxes: np.ndarray | None = None,
    top_k: int = 20,
    title: str = "",
) -> Path:
    """Writes the top-down picture (module doc).

    Args:
      path: output PNG.
      alpha: (W, L, H) opacity of the input grid.
      proposals: boxes in voxels of that grid, by descending score.
      gt_boxes: optional (G, 7) ground truth in the same voxels.
      top_k: draw the best ``top_k`` proposals.
      title: first line of the title.
    """
    plt = _pyplot()
    from matplotlib.lines import Line2D

    alpha = np.asarray(alpha, np.float32)
    w, l, _ = alpha.shape
    density = alpha.mean(axis=2)
    aspect = l / max(w, 1)
    fig, ax = plt.subplots(figsize=(7.0, max(3.0, 6.0 * aspect) + 0.8))
    ax.imshow(density.T, origin="lower", cmap="gray", extent=(0, w, 0, l), vmin=0.0,
              vmax=max(float(density.max()), 1e-6), interpolation="nearest")
    shown = proposals.top(top_k)
    cmap = plt.get_cmap(PROPOSAL_CMAP)
    colours = [cmap(i / max(len(shown) - 1, 1)) for i in range(len(shown))]
    handles = []
    if gt_boxes is not None and len(gt_boxes):
        _draw_boxes(ax, gt_boxes, [GT_COLOUR] * len(gt_boxes), 2.0)
        handles.append(Line2D([], [], color=GT_COLOUR, lw=2, label=f"ground truth ({len(gt_boxes)})"))
    _draw_boxes(ax, shown.boxes, colours, 1.3, "--")
    if shown.categories is not None:  # two-stage boxes: category and object probability
        for box, name, score, colour in zip(shown.boxes, shown.categories, shown.scores, colours):
            ax.text(float(box[0]), float(box[1]), f"{name} {score:.2f}", color=colour, fontsize=6,
                    ha="center", va="center", clip_on=True,
                    bbox=dict(facecolor="black", alpha=0.4, pad=0.5, linewidth=0))
    handles.append(Line2D([], [], color=cmap(0.0), lw=1.3, ls="--",
                          label=f"top {len(shown)} of {len(proposals)} proposals ({proposals.method})"))
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.8)
    ax.set_xlim(0, w)
    ax.set_ylim(0, l)
    ax.set_xlabel("x (voxels)")
    ax.set_ylabel("y (voxels)")
    ax.set_title(f"{title}\nmean alpha over z, grid {w}x{l}x{alpha.shape[2]}".strip(), fontsize=9)
    return _save_figure(fig, path)


def plot_heatmap(path, heatmap: Heatmap, grid_shape, *, proposals: Proposals | None = None,
                 top_k: int = 10, title: str = "") -> Path:
    """Writes the heat map PNG; the map's cells are drawn at their voxel positions, with the
    best ``top_k`` proposals outlined when given."""
    plt = _pyplot()

    values = np.asarray(heatmap.values, np.float32)
    wc, lc = values.shape
    w, l = grid_shape[0], grid_shape[1]
    fig, ax = plt.subplots(figsize=(7.0, max(3.0, 6.0 * l / max(w, 1)) + 0.8))
    image = ax.imshow(values.T, origin="lower", cmap="viridis", interpolation="nearest",
                      extent=(0, wc * heatmap.cell_voxels, 0, lc * heatmap.cell_voxels))
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    if proposals is not None:
        _draw_boxes(ax, proposals.top(top_k).boxes, ["white"] * top_k, 1.0, "--")
    ax.set_xlim(0, w)
    ax.set_ylim(0, l)
    ax.set_xlabel("x (voxels)")
    ax.set_ylabel("y (voxels)")
    ax.set_title(f"{title}\n{heatmap.kind}, max over z".strip(), fontsize=9)
    return _save_figure(fig, path)


def _score_colours(n: int, alpha: int) -> np.ndarray:
    """(n, 4) uint8 RGBA by rank, same colour map as the pictures."""
    plt = _pyplot()
    cmap = plt.get_cmap(PROPOSAL_CMAP)
    rgba = np.array([cmap(i / max(n - 1, 1)) for i in range(n)]).reshape(-1, 4)
    rgba = np.round(rgba * 255).astype(np.uint8)
    rgba[:, 3] = alpha
    return rgba


def boxes_mesh(boxes_world: np.ndarray, colours: np.ndarray):
    """One trimesh of all boxes: 8 vertices and 12 faces per box, face colours (n, 4)."""
    import trimesh

    boxes_world = np.asarray(boxes_world, np.float32).reshape(-1, 7)
    corners = np.asarray(box_corners(boxes_world), np.float64).reshape(-1, 3)
    faces = (BOX_FACES[None] + 8 * np.arange(len(boxes_world))[:, None, None]).reshape(-1, 3)
    face_colours = np.repeat(colours, len(BOX_FACES), axis=0)
    return trimesh.Trimesh(corners, faces, face_colors=face_colours, process=False)


def export_boxes(path, proposals: Proposals, *, top_k: int = 50, points_world: np.ndarray | None = None,
                 opacity: int = 90) -> Path:
    """Writes the best ``top_k`` proposals as a .ply or .glb in WORLD coordinates (metres).

    Args:
      path: ``*.ply`` (translucent box faces) or ``*.glb`` (boxes, edges, optional points).
      proposals: the proposals (their frame gives the world coordinates).
      top_k: how many boxes.
      points_world: optional (P, 3) points (e.g. occupied voxel centres), .glb only.
      opacity: face alpha 0..255.

    Raises:
      ValueError: another extension, or nothing to write (no proposals for .ply; no
        proposals and no points for .glb).
    """
    import trimesh

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".ply", ".glb"):
        raise ValueError(f"export_boxes: {path}: expected a .ply or .glb file name")
    shown = proposals.top(top_k)
    world = shown.boxes_world()
    colours = _score_colours(len(shown), opacity)
    if ext == ".ply":
        if len(shown) == 0:
            raise ValueError(f"export_boxes: {path}: no proposals to write")
        data = boxes_mesh(world, colours).export(file_type="ply")
    else:
        scene = trimesh.Scene()
        if len(shown):
            scene.add_geometry(boxes_mesh(world, colours), geom_name="proposals")
            corners = np.asarray(box_corners(world), np.float64)
            segments = corners[:, BOX_EDGES].reshape(-1, 2, 3)
            scene.add_geometry(trimesh.load_path(segments), geom_name="proposal_edges")
        if points_world is not None and len(points_world):
            pts = np.asarray(points_world, np.float64).reshape(-1, 3)
            scene.add_geometry(trimesh.PointCloud(pts, colors=np.tile([90, 90, 90, 255], (len(pts), 1))),
                               geom_name="occupied_voxels")
        if not scene.geometry:
            raise ValueError(f"export_boxes: {path}: no proposals and no points to write")
        data = scene.export(file_type="glb")
    return files.write_bytes(path, data)


def occupied_points(alpha: np.ndarray, frame, threshold: float = 0.5, max_points: int = 20000,
                    seed: int = 0) -> np.ndarray:
    """(P, 3) world centres (metres) of voxels with alpha > threshold, at most ``max_points``
    (an evenly seeded subsample)."""
    idx = np.argwhere(np.asarray(alpha) > threshold)
    if len(idx) > max_points:
        idx = idx[np.sort(np.random.default_rng(seed).choice(len(idx), max_points, replace=False))]
    return np.asarray(frame.voxel_to_world_points(idx.astype(np.float32) + 0.5), np.float64)
