"""A hash-grid field built in closed form from a generated room's oracle grid.

Why not a fitted NeRF: fitting takes minutes on this CPU, and its reconstruction error would
blur what the editing tests check (does the depth move to what lies behind the removed
object?). This field is a regular `nerfrpn_jax.nerf.field` field (same code path for
sampling, rendering, the occupancy grid, editing, snapshots, the one-graph detector): one
dense hash-grid level whose vertices are the oracle grid's voxel centres and hold
(log sigma, colour logits) of their voxel, and 8-wide
ReLU MLPs set to pass those 4 features through (x = relu(x) - relu(-x)), so the field's
log density and colour are the trilinear interpolation of the vertex values.
"""

import math

import numpy as np
from scipy import ndimage

from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid

ALPHA_MAX = 0.999  # opacity cap of one voxel step (log sigma stays finite)
SIGMA_MIN = 1e-3  # density of empty space, per field unit
WIDTH = 8


def oracle_field(rgbsigma, frame, border: int = 2):
    """(params, FieldConfig) of the field of a (W, L, H, 4) RGB + alpha grid on ``frame``
    (a `nerfrpn_jax.boxes.GridFrame` with cubic voxels, world metres).

    The dense level's vertices are the voxel centres (``border`` empty vertices around
    them), so the field sampled at a voxel centre gives that voxel's value: sigma =
    -log(1 - alpha) per voxel step, and the colour of the voxel (empty voxels take the
    colour of the nearest occupied one, so surfaces do not blend towards black).
    """
    vs = float(frame.voxel_size[0])
    if not np.allclose(frame.voxel_size, vs):
        raise ValueError(f"oracle_field: needs cubic voxels, found {frame.voxel_size}")
    res = np.asarray(frame.resolution)
    r = int(res.max()) + 2 * border - 1  # lattice cells across the unit cube
    n = r + 1
    # Vertex v of the dense level sits at q = (v - 0.5) / r; voxel centre idx at v = idx + border.
    scale = 1.0 / (r * vs)
    offset = field_lib.cycle_axes((border - 1.0) / r - np.asarray(frame.bbox_min) * scale)
    field_frame = field_lib.FieldFrame(scale, tuple(offset), 1.0)
    grid = hashgrid.HashGridConfig(n_levels=1, n_features=4, log2_table_size=int(math.ceil(math.log2(n**3))),
                                   base_resolution=n, per_level_scale=1.0)
    assert grid.level_is_dense()[0] and grid.level_resolutions()[0] == n

    alpha = np.clip(rgbsigma[..., 3].astype(np.float64), 0.0, ALPHA_MAX)
    sigma = -np.log1p(-alpha) / (vs * scale)
    solid = alpha > 0.05
    nearest = ndimage.distance_transform_edt(~solid, return_distances=False, return_indices=True)
    if solid.any():
        rgb = np.clip(rgbsigma[..., :3][tuple(nearest)], 1e-3, 1 - 1e-3)
    else:
        rgb = np.full(alpha.shape + (3,), 0.5)
    features = np.concatenate([np.log(np.maximum(sigma, SIGMA_MIN))[..., None], np.log(rgb / (1 - rgb))], -1)
    lattice = np.zeros((n, n, n, 4), np.float64)  # indexed by q axes (y, z, x of the world)
    lattice[..., 0] = math.log(SIGMA_MIN)
    w, l, h = res
    lattice[border:border + l, border:border + h, border:border + w] = features.transpose(1, 2, 0, 3)
    table = np.zeros((grid.n_entries, 4), np.float32)
    table[: n**3] = lattice.transpose(2, 1, 0, 3).reshape(-1, 4)  # dense index i + j n + k n^2

    split = np.zeros((4, WIDTH), np.float32)  # feature f -> hidden (relu(f), relu(-f))
    for f in range(4):
        split[f, 2 * f], split[f, 2 * f + 1] = 1.0, -1.0
    merge = np.zeros((WIDTH, field_lib.DENSITY_OUT_DIM), np.float32)  # g[f] = h[2f] - h[2f + 1]
    for f in range(4):
        merge[2 * f, f], merge[2 * f + 1, f] = 1.0, -1.0
    colour_in = np.zeros((field_lib.DENSITY_OUT_DIM + 16, WIDTH), np.float32)  # g[1:4] split again
    for c in range(3):
        colour_in[1 + c, 2 * c], colour_in[1 + c, 2 * c + 1] = 1.0, -1.0
    colour_out = np.zeros((WIDTH, 3), np.float32)
    for c in range(3):
        colour_out[2 * c, c], colour_out[2 * c + 1, c] = 1.0, -1.0
    config = field_lib.FieldConfig(grid=grid, frame=field_frame, width=WIDTH, colour_activation="sigmoid")
    params = {"hash": table, "density": [split, merge],
              "colour": [colour_in, np.eye(WIDTH, dtype=np.float32), colour_out]}
    field_lib.check_params(params, config)
    return params, config
