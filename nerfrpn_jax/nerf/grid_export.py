"""A field exported as a grid: the box to sample it in, and the features file it is written to.

* `occupied_box`: the world box (metres) an instant-ngp snapshot's density grid marks occupied;
* `write_features`: a sampled (W, L, H, 4) grid written as a features ``.npz`` of the
  released layout (`nerfrpn_jax.data.layout.save_scene`), inside a dataset when the path is
  ``ROOT/features/NAME.npz`` (`nerfrpn_jax.data.layout.scene_location`), else as one file.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import numpy as np


def occupied_box(snap):
    """World box (metres) of the density grid's occupied cells (optical thickness > 0.01),
    or of the field's cube when there is no density grid or nothing is occupied."""
    frame = snap.field_config.frame
    if snap.density_grid is not None:
        for cascade in range(snap.density_grid.shape[0]):
            occ = snap.density_grid[cascade] > 0.01
            if occ.any():
                size = occ.shape[0]
                idx = np.argwhere(occ)
                half = 2.0 ** (cascade - 1)
                lo_q = 0.5 - half + idx.min(0) / size * 2 * half
                hi_q = 0.5 - half + (idx.max(0) + 1) / size * 2 * half
                a, b = frame.field_to_world(lo_q), frame.field_to_world(hi_q)
                return np.minimum(a, b), np.maximum(a, b)
    return frame.world_aabb()


def write_features(out, rgbsigma, grid, density_mode, boxes=None, categories=None, extra=None) -> str:
    """Writes a sampled grid with `layout.save_scene` (see `nerf sample --help`).

    Args:
      out: ``ROOT/features/NAME.npz`` (written into that dataset, with its obb file) or any
        other ``.npz`` path.
      rgbsigma: (W, L, H, 4) float32 grid.
      grid: its `nerfrpn_jax.boxes.GridFrame` (bbox_min, bbox_max in metres).
      density_mode: the density convention of channel 3 (`nerfrpn_jax.data.DENSITY_MODES`).
      boxes: (G, 7) voxel boxes, or None (none).
      categories, extra: passed to `save_scene`.

    Returns: the path written.
    """
    from nerfrpn_jax.data import layout

    boxes = np.zeros((0, 7), np.float32) if boxes is None else boxes
    where = layout.scene_location(out)
    kwargs = dict(density=density_mode, categories=categories, extra=extra)
    if where is not None:
        return str(layout.save_scene(*where, rgbsigma, grid.bbox_min, grid.bbox_max, boxes, **kwargs))
    if not out.endswith(".npz"):
        raise ValueError(f"--out {out}: expected a .npz path")
    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        stem = os.path.basename(out)[: -len(".npz")]
        written = layout.save_scene(tmp, stem, rgbsigma, grid.bbox_min, grid.bbox_max, boxes, **kwargs)
        shutil.move(str(written), out)
    return out
