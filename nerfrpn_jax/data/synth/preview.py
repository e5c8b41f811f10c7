"""Preview PNG of a scene: top-down density with the label boxes, and one rendered view."""

from __future__ import annotations


import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.boxes.convention import box_corners_bev
from nerfrpn_jax.data.synth.cameras import Intrinsics, look_at
from nerfrpn_jax.data.synth.render import render_views
from nerfrpn_jax.data.synth.scene import padded_box_op


def overview_camera(scene) -> np.ndarray:
    """(4, 4) c2w of a wide view from high in a corner looking across the room."""
    lo, hi = scene.room.interior_min, scene.room.interior_max
    best = None
    for sx in (-1, 1):
        for sy in (-1, 1):
            eye = np.array(
                [sx * (0.5 * scene.room.size[0] - 0.35), sy * (0.5 * scene.room.size[1] - 0.35), hi[2] - 0.35]
            )
            eye = scene.room.to_world(eye)
            clearance = scene.parts.signed_distance(eye[None]).min()
            if best is None or clearance > best[0]:
                best = (clearance, eye)
    target = scene.room.to_world(np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.6]))
    return look_at(best[1], target)


def top_down_density(scene) -> np.ndarray:
    """(W, L) mean alpha over the voxel layers strictly between floor and ceiling (so the
    image shows furniture, not the floor slab)."""
    alpha = scene.alpha
    frame = scene.frame
    z = frame.bbox_min[2] + (np.arange(frame.resolution[2]) + 0.5) * frame.voxel_size[2]
    half_voxel = 0.5 * frame.voxel_size[2]
    layers = (z > 0.02 + half_voxel) & (z < scene.room.size[2] - half_voxel - 0.02)
    return alpha[:, :, layers].mean(axis=2)


def write_preview(scene, path: str, rendered: np.ndarray | None = None, size: int = 320) -> None:
    """Writes ``path`` (PNG): density projection with rotated GT rectangles and category names
    (voxel units, x right, y up), next to ``rendered`` ((H, W, 3) in [0, 1]) or a fresh
    overview render."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import PowerNorm
    from matplotlib.patches import Polygon

    if rendered is None:
        intr = Intrinsics.from_fov(size, int(size * 0.75), 80.0)
        rendered = render_views(
            scene.mesh, intr, overview_camera(scene)[None], scene.room.light_position
        )[0][0]
    density = top_down_density(scene)
    corners = padded_box_op(box_corners_bev, scene.boxes_voxel)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.2]})
    ax = axes[0]
    res = scene.frame.resolution
    norm = PowerNorm(0.5, vmin=0.0, vmax=max(0.5, float(density.max())))  # lifts low furniture
    ax.imshow(density.T, origin="lower", cmap="magma", extent=(0, res[0], 0, res[1]), norm=norm)
    colours = plt.get_cmap("tab20")
    for k, (c, cat) in enumerate(zip(corners, scene.categories)):
        ax.add_patch(Polygon(c, closed=True, fill=False, edgecolor=colours(k % 20), linewidth=1.6))
        centre = c.mean(axis=0)
        label_box = dict(facecolor=colours(k % 20), alpha=0.6, pad=0.8, linewidth=0)
        ax.text(centre[0], centre[1], cat.replace("_", " "), color="white", fontsize=6.5, ha="center",
                va="center", bbox=label_box)
    ax.set_xlim(0, res[0])
    ax.set_ylim(0, res[1])
    ax.set_xlabel("x (voxels)")
    ax.set_ylabel("y (voxels)")
    ax.set_title(
        f"{scene.name}: {scene.room_type}, {len(scene.categories)} objects, grid {tuple(res)}", fontsize=9
    )
    axes[1].imshow(np.clip(rendered, 0, 1))
    axes[1].set_axis_off()
    axes[1].set_title("rendered view", fontsize=9)
    fig.tight_layout()
    files.save_figure(fig, path, dpi=110)
