"""Test-time augmentation: the detector run on mirrored views of a scene, their boxes fused.

With ``tta="flips"`` every scene of a padded batch is seen four times, as it is and mirrored
in x, in y and in both (`FLIP_VIEWS`). A mirror reverses the REAL voxels of the axis (the
first ``n`` of the padded grid, ``n`` from the mask: `two_stage.sizes_from_mask`), so each
view is exactly the grid a mirrored scene file would give, zero padding after it. The views
go one after another through the chosen inference path (`two_stage.network_detections`: the
RPN or the second stage); each view's boxes are mirrored back (``x -> n - x``, ``theta ->
-theta``, the inverse of `nerfrpn_jax.data.augment.flip_x` on the real extent) and all of them
are fused per scene by `nerfrpn_jax.boxes.fusion.fuse_boxes_3d` at IoU ``fuse_iou``: boxes the
views agree on are averaged, and a box only one view found keeps a quarter of its score.

Scores: the fused score (the mean score of a cluster times the fraction of views in it, at
most 1). The other per-box fields (``levels``, ``roi_indices``, ``rpn_scores``, ``categories``,
``category_scores``) are those of each cluster's highest-scoring box; ``num_fused`` (K,)
counts its members. Output slots: as many as one view's (K). Units voxels, static shapes,
traceable; the cost is four forward passes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes import convention as cv
from nerfrpn_jax.boxes.fusion import fuse_boxes_3d
from nerfrpn_jax.models import two_stage

TTA_MODES = ("none", "flips")
# (mirror x, mirror y) per view; view 0 is the scene as it is.
FLIP_VIEWS = ((False, False), (True, False), (False, True), (True, True))
DEFAULT_FUSE_IOU = 0.45  # chosen on validation rooms (README, "Test-time augmentation")


def check_tta(tta: str) -> str:
    """``tta`` if it is one of `TTA_MODES`, else ValueError naming them."""
    if tta not in TTA_MODES:
        raise ValueError(f"tta must be one of {', '.join(TTA_MODES)}, found {tta!r}")
    return tta


def _mirror(array, n, axis: int):
    """Reverses the first ``n`` entries of ``array`` along ``axis`` (one scene, no batch)."""
    index = jnp.arange(array.shape[axis])
    return jnp.take(array, jnp.where(index < n, n - 1 - index, index), axis=axis)


def flip_views(grid, mask, sizes):
    """The `FLIP_VIEWS` of a padded batch, scene-major (scene b's views at b * 4 + v).

    Args: grid (B, W, L, H, C), mask (B, W, L, H) bool, sizes (B, 3) unpadded extent, voxels.
    Returns: (grid, mask, sizes) with batch 4B; a mirrored axis' size is its real voxel count.
    """
    extent = two_stage.sizes_from_mask(mask).astype(jnp.int32)

    def one(g, m, size, n):
        views = []
        for fx, fy in FLIP_VIEWS:
            vg, vm, vs = g, m, size
            for flip, axis in ((fx, 0), (fy, 1)):
                if flip:
                    vg, vm = _mirror(vg, n[axis], axis), _mirror(vm, n[axis], axis)
                    vs = vs.at[axis].set(n[axis].astype(vs.dtype))
            views.append((vg, vm, vs))
        return tuple(jnp.stack(parts) for parts in zip(*views))

    grids, masks, view_sizes = jax.vmap(one)(grid, mask, jnp.asarray(sizes, jnp.float32), extent)
    flat = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
    return flat(grids), flat(masks), flat(view_sizes)


def unflip_boxes(boxes, extent):
    """Boxes of the `FLIP_VIEWS` of one scene back in its own frame.

    Args: boxes (V, K, 7) voxels of each view, extent (3,) real voxels of the scene.
    Returns: (V, K, 7), theta wrapped to [-pi/2, pi/2).
    """
    out = []
    for v, (fx, fy) in enumerate(FLIP_VIEWS):
        b = boxes[v]
        for flip, axis in ((fx, cv.X), (fy, cv.Y)):
            if flip:
                b = b.at[:, axis].set(extent[axis] - b[:, axis]).at[:, cv.THETA].set(-b[:, cv.THETA])
        out.append(b.at[:, cv.THETA].set(cv.wrap_angle(b[:, cv.THETA])))
    return jnp.stack(out)


def fuse_views(dets: dict, mask, fuse_iou: float) -> dict:
    """Per-scene fusion of the views' detections (module doc).

    Args:
      dets: detections of the 4B views (``boxes`` (4B, K, 7), ``scores``, ``valid`` and any
        other (4B, K) fields), scene-major as `flip_views` makes them.
      mask: (B, W, L, H) bool real voxels of the original batch.
      fuse_iou: IoU above which boxes of a scene are fused.

    Returns: the same fields for the B scenes, (B, K, ...), plus ``num_fused`` (B, K) int32.
    """
    views = len(FLIP_VIEWS)
    k = dets["scores"].shape[1]
    per_scene = jax.tree.map(lambda a: a.reshape((-1, views) + a.shape[1:]), dets)
    extent = two_stage.sizes_from_mask(mask)

    def one(d, n):
        boxes = unflip_boxes(d["boxes"], n).reshape(-1, 7)
        valid = d["valid"].reshape(-1)
        fused = fuse_boxes_3d(boxes, jnp.where(valid, d["scores"].reshape(-1), -jnp.inf), fuse_iou, k,
                              num_views=views, valid=valid)
        ok = fused["valid"]
        out = {}
        for name, a in d.items():
            if name not in ("boxes", "scores", "valid"):  # the cluster keeper's value
                kept = a.reshape((-1,) + a.shape[2:])[fused["indices"]]
                out[name] = jnp.where(ok.reshape((-1,) + (1,) * (kept.ndim - 1)), kept, jnp.zeros((), a.dtype))
        return {**out, "boxes": fused["boxes"], "scores": fused["scores"], "valid": ok,
                "num_fused": fused["counts"]}

    return jax.lax.map(lambda args: one(*args), (per_scene, extent))


def tta_detections(detector, variables, grid, mask, sizes, stage: str = "auto",
                   fuse_iou: float = DEFAULT_FUSE_IOU):
    """`two_stage.network_detections` with flip test-time augmentation (module doc). The views
    run one after another (`jax.lax.map`, batch B each), as the staged path runs them.

    Returns (detections, rpn_outputs): the fused (B, K, ...) detections and the RPN head's raw
    outputs of the unmirrored views (batch B)."""
    views = len(FLIP_VIEWS)
    view_major = lambda a: jnp.swapaxes(a.reshape((-1, views) + a.shape[1:]), 0, 1)  # noqa: E731
    scene_major = lambda a: jnp.swapaxes(a, 0, 1).reshape((-1,) + a.shape[2:])  # noqa: E731
    per_view = jax.tree.map(view_major, flip_views(grid, mask, sizes))
    dets, outputs = jax.lax.map(
        lambda v: two_stage.network_detections(detector, variables, *v, stage), per_view)
    first = jax.tree.map(lambda a: a[0], outputs)
    return fuse_views(jax.tree.map(scene_major, dets), mask, fuse_iou), first
