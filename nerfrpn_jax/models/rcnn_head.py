"""The second-stage head (paper supplement, Fig. "Binary Classification Network").

Input: RoI features pooled to ``(..., S, S, S, C)`` (`roi_align`, S = 3), bins along the RoI's
(w, l, h) axes. Optionally ``num_convs`` (paper: 0 or 2) x (conv 3^3 SAME, ``conv_width``
channels, + ReLU); then flatten. Beyond the paper (off by default), ``roi_geometry`` appends
the RoI's own size, `roi_geometry_features` of the RoI boxes (..., 7) passed beside the pooled
features: RoI align samples each RoI on a grid in its own normalised frame, so the pooled
features alone carry its size only through the FPN level and the context, while object
categories (bed / nightstand, wardrobe / cabinet) differ mostly in size.

Beyond the paper (off by default), ``grid_width`` > 0 adds a branch on the INPUT grid pooled in
each RoI (`two_stage.pool_rois`: ``grid_pooled`` (..., G, G, G, C_in), trilinear, stride 1):
the FPN's coarsest useful level samples a 4 x 4-voxel chair on one or two cells, too few to show
which way it stands, while the input grid resolves its footprint voxel by voxel. The branch is
2 x (conv 3^3 + ReLU; ``grid_width`` then 2 ``grid_width`` channels, the second stride 2),
flatten, a 64-wide ReLU layer, and its own zero-initialised linear outputs added to the three
below, so a head warm-started from one without the branch (`train.loop.warm_start`) begins
exactly where that one was. Then three linear outputs:

* ``logits`` (..., 2): objectness, softmax over (non-object, object);
* ``deltas`` (..., 7): box refinement in the RoI's frame (`roi_coder`, paper eq. 7);
* ``category_logits`` (..., K + 1), only when ``num_categories`` K > 0: softmax over
  background (index 0) and the K object categories (1..K).

Initialisation as Detectron's box head predictors: objectness and category kernels N(0, 0.01),
delta kernel N(0, 0.001), biases 0, so a fresh head predicts the RoIs themselves.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfrpn_jax.boxes.convention import BOX_DIM, H, L, W
from nerfrpn_jax.models.conv3d import Conv3D
from nerfrpn_jax.models.roi_coder import NUM_DELTAS

GEOMETRY_FEATURES = 3
GRID_EMBED_WIDTH = 64
_MIN_SIZE_VOXELS = 0.5  # padded (all-zero) RoI rows stay finite


def roi_geometry_features(rois):
    """Yaw-invariant size features of RoIs: (..., 7) boxes, voxels -> (..., 3) float32
    ``log`` of (longer horizontal side, shorter horizontal side, height), each side clipped
    below at 0.5 voxel (so the w / l parameterisation and padded zero rows do not matter)."""
    rois = jnp.asarray(rois, jnp.float32)
    if rois.shape[-1] != BOX_DIM:
        raise ValueError(f"roi_geometry_features: expected boxes (..., {BOX_DIM}), found {tuple(rois.shape)}")
    w, l, h = (jnp.maximum(rois[..., i], _MIN_SIZE_VOXELS) for i in (W, L, H))
    return jnp.log(jnp.stack([jnp.maximum(w, l), jnp.minimum(w, l), h], axis=-1))


class RCNNHead(nn.Module):
    """Objectness, RoI-frame box deltas and optional categories from pooled RoI features.

    Attributes:
      num_convs: 3^3 conv + ReLU layers before flattening (paper: optional 2).
      conv_width: their channels (None: the input's C).
      num_categories: K object categories (0: no category output).
      roi_geometry: append `roi_geometry_features` of the RoIs (then ``rois`` is required).
      grid_width: channels of the input-grid branch (module doc; 0: no branch, then
        ``grid_pooled`` must be None, else it is required).
      lowering, mixed_precision: passed to every `Conv3D`.
    """

    num_convs: int = 0
    conv_width: int | None = None
    num_categories: int = 0
    roi_geometry: bool = False
    grid_width: int = 0
    lowering: str = "auto"
    mixed_precision: bool = False

    @nn.compact
    def __call__(self, pooled: jax.Array, rois: jax.Array | None = None,
                 grid_pooled: jax.Array | None = None) -> dict:
        """pooled (..., S, S, S, C); rois (..., 7) voxels, the boxes they were pooled from
        (needed with ``roi_geometry``, else unused); grid_pooled (..., G, G, G, C_in), the input
        grid in the same RoIs (with ``grid_width`` > 0) -> dict of (..., D) outputs."""
        if pooled.ndim < 4 or not pooled.shape[-4] == pooled.shape[-3] == pooled.shape[-2]:
            raise ValueError(f"RCNNHead: expected pooled features (..., S, S, S, C), found "
                             f"{tuple(pooled.shape)}")
        lead = pooled.shape[:-4]
        if self.roi_geometry and (rois is None or tuple(rois.shape) != lead + (BOX_DIM,)):
            raise ValueError(f"RCNNHead(roi_geometry=True): expected rois {lead + (BOX_DIM,)} beside "
                             f"pooled features {tuple(pooled.shape)}, found "
                             f"{None if rois is None else tuple(rois.shape)}")
        if self.grid_width > 0:
            ok = (grid_pooled is not None and tuple(grid_pooled.shape[:-4]) == lead
                  and grid_pooled.shape[-4] == grid_pooled.shape[-3] == grid_pooled.shape[-2])
            want = f"grid_pooled {lead} + (G, G, G, C_in)"
        else:
            ok, want = grid_pooled is None, "no grid_pooled"
        if not ok:
            raise ValueError(f"RCNNHead(grid_width={self.grid_width}): expected {want}, found "
                             f"{None if grid_pooled is None else tuple(grid_pooled.shape)}")
        x = pooled.reshape((-1,) + pooled.shape[-4:])
        width = self.conv_width or pooled.shape[-1]
        for i in range(self.num_convs):
            x = nn.relu(Conv3D(width, 3, name=f"conv_{i}", lowering=self.lowering,
                               mixed_precision=self.mixed_precision)(x))
        x = x.reshape((x.shape[0], -1))
        if self.roi_geometry:
            x = jnp.concatenate([x, roi_geometry_features(rois).reshape((-1, GEOMETRY_FEATURES))
                                 .astype(x.dtype)], axis=-1)
        zeros = nn.initializers.zeros_init()
        out = {
            "logits": nn.Dense(2, kernel_init=nn.initializers.normal(0.01), bias_init=zeros,
                               name="objectness")(x),
            "deltas": nn.Dense(NUM_DELTAS, kernel_init=nn.initializers.normal(0.001),
                               bias_init=zeros, name="deltas")(x),
        }
        if self.num_categories > 0:
            out["category_logits"] = nn.Dense(self.num_categories + 1,
                                              kernel_init=nn.initializers.normal(0.01),
                                              bias_init=zeros, name="category")(x)
        if self.grid_width > 0:
            conv = dict(lowering=self.lowering, mixed_precision=self.mixed_precision)
            g = grid_pooled.reshape((-1,) + grid_pooled.shape[-4:]).astype(x.dtype)
            g = nn.relu(Conv3D(self.grid_width, 3, name="grid_conv_0", **conv)(g))
            g = nn.relu(Conv3D(2 * self.grid_width, 3, strides=2, name="grid_conv_1", **conv)(g))
            g = nn.relu(nn.Dense(GRID_EMBED_WIDTH, name="grid_embed")(g.reshape((g.shape[0], -1))))
            for key, name in (("logits", "grid_objectness"), ("deltas", "grid_deltas"),
                              ("category_logits", "grid_category")):
                if key in out:
                    out[key] = out[key] + nn.Dense(out[key].shape[-1], kernel_init=zeros,
                                                   bias_init=zeros, name=name)(g)
        return {k: v.reshape(lead + v.shape[-1:]) for k, v in out.items()}


def objectness_scores(logits):
    """Object probability from the 2-way logits: (..., 2) -> (...)."""
    return jax.nn.softmax(logits, axis=-1)[..., 1]


def category_predictions(category_logits):
    """Best object category (background excluded) and its probability.

    (..., K + 1) -> (category (...) int32 in 1..K, probability (...) under the full softmax)."""
    probs = jax.nn.softmax(category_logits, axis=-1)[..., 1:]
    return (jnp.argmax(probs, axis=-1) + 1).astype(jnp.int32), jnp.max(probs, axis=-1)
