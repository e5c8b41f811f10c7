"""What the detector looks at in a NeRF: the score's sensitivity to the density per voxel.

For the best proposals of `nerfrpn_jax.pipeline.graph.field_to_proposals`,
`density_saliency` differentiates the sum of their scores with respect to the alpha of
every voxel of the sampling grid (alpha = 1 - exp(-sigma * delta), the density convention
the detector reads), through resampling, padding, the backbone, FPN and head, in one
compiled program. NMS and top-k only select which proposals count; the proposals are
those of the unperturbed field.

`write_saliency` writes ``saliency.npz`` (the per-voxel gradient, its top-down maximum,
the proposals explained) and ``saliency.png`` (the top-down map of max over z of
|d score / d alpha|, x right and y up in voxels of the sampling grid, with the proposals'
outlines), through `nerfrpn_jax.files`.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.boxes import box_corners_bev
from nerfrpn_jax.pipeline import graph

NPZ_FILE = "saliency.npz"
PNG_FILE = "saliency.png"


_COMPILED: dict = {}


def _value_and_gradient(detector, plan: graph.SamplingPlan, top: int):
    """jit of (field_params, variables, alpha_offset) -> ((score sum, proposals), d/d offset),
    one executable per (detector configs, plan, top); a two-stage model's default stage."""
    key = (detector.config, getattr(detector, "second", None), plan, top)
    if key not in _COMPILED:
        def objective(offset, field_params, variables):
            props = graph.field_to_proposals(field_params, variables, detector, plan, top_k=top,
                                             alpha_offset=offset)
            return jnp.where(props["valid"], props["scores"], 0.0).sum(), props

        _COMPILED[key] = jax.jit(jax.value_and_grad(objective, has_aux=True))
    return _COMPILED[key]


def density_saliency(field_params, variables, detector, plan: graph.SamplingPlan, *, top: int = 3,
                     alpha_offset=None) -> dict:
    """The gradient of the sum of the ``top`` best valid scores w.r.t. each voxel's alpha.

    Args:
      alpha_offset: optional (W, L, H) added to the sampled alpha before detection (the
        point the gradient is taken at; default zero: the field as it is).

    Returns:
      dict of host numpy arrays: ``gradient`` (W, L, H) d(sum of scores)/d alpha (voxels of
      ``plan.grid``), ``top_down`` (W, L) max over z of its magnitude, ``boxes`` (top, 7)
      voxels, ``scores`` (top,), ``valid`` (top,), ``objective`` the score sum.
    """
    if alpha_offset is None:
        alpha_offset = np.zeros(plan.grid.resolution, np.float32)
    (value, props), gradient = _value_and_gradient(detector, plan, top)(
        jnp.asarray(alpha_offset), field_params, variables)
    gradient = np.asarray(gradient)
    return {"gradient": gradient, "top_down": np.abs(gradient).max(axis=2),
            "boxes": np.asarray(props["boxes"]), "scores": np.asarray(props["scores"]),
            "valid": np.asarray(props["valid"]), "objective": float(value)}


def write_saliency(out_dir, saliency: dict, *, title: str = "") -> dict[str, Path]:
    """Writes ``saliency.npz`` and ``saliency.png`` (module doc); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    out = Path(out_dir)
    valid = saliency["valid"]
    paths = {"npz": files.save_npz(out / NPZ_FILE, {
        "gradient": saliency["gradient"].astype(np.float32),
        "top_down": saliency["top_down"].astype(np.float32),
        "boxes_voxel": saliency["boxes"][valid].astype(np.float32),
        "scores": saliency["scores"][valid].astype(np.float32),
        "what": np.array("d(sum of the listed proposals' scores) / d(alpha) per voxel of the sampling grid"),
    })}
    top_down = saliency["top_down"]
    w, l = top_down.shape
    fig, ax = plt.subplots(figsize=(6, 6 * l / max(w, 1) + 0.6))
    image = ax.imshow(top_down.T, origin="lower", extent=(0, w, 0, l), cmap="magma")
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="max over z of |d score / d alpha|")
    boxes = saliency["boxes"][valid]
    outlines = np.asarray(box_corners_bev(np.asarray(boxes, np.float32))) if len(boxes) else []
    for rank, corners in enumerate(outlines):
        ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor="#00e5ff", linewidth=1.5))
        ax.text(*corners.mean(axis=0), f"#{rank}", color="#00e5ff", fontsize=8, ha="center", va="center")
    ax.set_xlabel("x (voxels)")
    ax.set_ylabel("y (voxels)")
    scores = ", ".join(f"{s:.3f}" for s in saliency["scores"][valid])
    what = f"score sensitivity to density, top {len(boxes)} ({scores})"
    ax.set_title((title + "\n" if title else "") + what, fontsize=9)
    paths["png"] = files.save_figure(fig, out / PNG_FILE, dpi=110, bbox_inches="tight")
    return paths
