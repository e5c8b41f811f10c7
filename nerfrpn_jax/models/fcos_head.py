"""The anchor-free (FCOS) 3D RPN head (paper Sec. 3.3, Fig. 3b) and its locations / decoding.

Towers, shared across levels: a classification and a box tower, each ``num_convs`` x
(conv 3^3 width -> width + GroupNorm + ReLU). Outputs via 3^3 convs: 1 objectness logit on the
cls tower; 8 box values and 1 centerness logit on the box tower. The 8 box values are the 6
distances from the location to the faces of the box's axis-aligned hull,
``(x - xmin, y - ymin, z - zmin, xmax - x, ymax - y, zmax - z)``, in units of the level
stride (multiplied by a learnable per-level scale, init 1, then ReLU), and the midpoint
offsets ``(alpha, beta)`` of `box_coder` (unscaled; the reference also multiplies them by the
level scale, which only rescales their learning rate). Conv kernels N(0, 0.01), biases 0, the
cls bias ``-log(99)`` (prior 0.01); GroupNorm eps 1e-5 as in PyTorch.

Parameter count at width 256, 4 convs: 14,231,050 for towers, norms and output convs, plus one
scale per level. The authors' code allocates 5 scales (a leftover of the 5-level 2D FCOS) while
using 4 levels, which gives their 14,231,055; ``num_scales=5`` reproduces that count exactly
(the 5th scale is never used), the default ``num_scales=None`` allocates one per level
(14,231,054).

GroupNorm groups: ``num_groups=None`` means ``gcd(32, width)``, i.e. 32 groups for every width
that is a multiple of 32 (the paper); otherwise the largest power of two dividing the width, at
most 32 (width 16 -> 16 groups of 1 channel, width 48 -> 16 groups of 3).
An explicit ``num_groups`` must divide the width.

Locations (voxel coordinates of the input grid, where voxel j covers [j, j + 1) as in
`convention.GridFrame`): cell ``i`` of a level with stride ``s`` covers ``[i s, (i + 1) s)`` and
its location is ``i * s + s // 2`` (the released code's formula): exactly the cell centre for the
even strides used here (half a voxel below it for an odd stride).
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfrpn_jax.models import box_coder
from nerfrpn_jax.models.conv3d import Conv3D

_INIT = nn.initializers.normal(stddev=0.01)
PRIOR_PROB = 0.01
BOX_DIM = 8  # 6 distances + (alpha, beta)


def level_locations(level_shape: Sequence[int], stride: int):
    """(W_l, L_l, H_l, 3) float32 location of every cell, ``i * stride + stride // 2`` (voxels)."""
    axes = [jnp.arange(n, dtype=jnp.float32) * stride + stride // 2 for n in level_shape]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)


def decode_boxes(box, locations, stride):
    """Oriented boxes from FCOS box outputs.

    Args:
      box: (..., 8) six hull-face distances in units of `stride`, then (alpha, beta).
      locations: (..., 3) voxel positions the distances are measured from (broadcastable).
      stride: scalar or (...) array, voxels per distance unit.

    Returns:
      (..., 7) boxes in voxels, theta in [-pi/2, pi/2) (`box_coder.midpoint_to_boxes`).
    """
    box = jnp.asarray(box)
    stride = jnp.asarray(stride, box.dtype)[..., None]
    dist = box[..., :6] * stride
    hull = jnp.concatenate([locations - dist[..., :3], locations + dist[..., 3:]], axis=-1)
    return box_coder.midpoint_to_boxes(hull, box[..., 6:8])


def default_num_groups(width: int) -> int:
    """GroupNorm groups for a tower of `width` channels: gcd(32, width)."""
    return math.gcd(32, int(width))


class FCOSHead(nn.Module):
    """FCOS RPN head over a list of (B, W_l, L_l, H_l, width) feature maps.

    Attributes:
      width: channels (must equal the FPN's; 256 in the paper).
      num_convs: tower depth (4).
      num_levels: pyramid levels the head is called on (4).
      num_groups: GroupNorm groups; None -> `default_num_groups(width)`.
      num_scales: learnable level scales allocated; None -> one per level (`num_levels`), at
        least `num_levels`; 5 reproduces the authors' parameter count (module doc).
      lowering, mixed_precision: passed to every `Conv3D`.

    Returns (per level, a dict): ``cls_logits`` (B, W_l, L_l, H_l), ``box`` (B, W_l, L_l, H_l, 8)
    (6 non-negative distances in strides, alpha, beta), ``centerness_logits`` (B, W_l, L_l, H_l).
    """

    width: int = 256
    num_convs: int = 4
    num_levels: int = 4
    num_groups: int | None = None
    num_scales: int | None = None
    lowering: str = "auto"
    mixed_precision: bool = False

    def setup(self):
        groups = self.num_groups or default_num_groups(self.width)
        if self.width % groups:
            raise ValueError(f"FCOSHead: num_groups={groups} does not divide width={self.width}")
        conv = dict(kernel_size=(3, 3, 3), kernel_init=_INIT, lowering=self.lowering,
                    mixed_precision=self.mixed_precision)

        def tower(name):
            layers = []
            for i in range(self.num_convs):
                layers.append(Conv3D(self.width, name=f"{name}_conv_{i}", **conv))
                layers.append(nn.GroupNorm(num_groups=groups, epsilon=1e-5, name=f"{name}_gn_{i}"))
            return layers

        self.cls_tower = tower("cls_tower")
        self.box_tower = tower("bbox_tower")
        prior_bias = -math.log((1 - PRIOR_PROB) / PRIOR_PROB)
        self.cls_out = Conv3D(1, bias_init=nn.initializers.constant(prior_bias), name="cls_logits", **conv)
        self.box_out = Conv3D(BOX_DIM, name="bbox_pred", **conv)
        self.ctr_out = Conv3D(1, name="centerness", **conv)
        num_scales = self.num_scales or self.num_levels
        if num_scales < self.num_levels:
            raise ValueError(f"FCOSHead: num_scales={num_scales} < num_levels={self.num_levels}")
        self.scales = self.param("scales", nn.initializers.ones_init(), (num_scales,))

    @staticmethod
    def _run_tower(layers, x):
        for layer in layers:
            x = layer(x)
            if isinstance(layer, nn.GroupNorm):
                x = nn.relu(x)
        return x

    def __call__(self, features: Sequence[jax.Array]) -> list[dict]:
        if len(features) != self.num_levels:
            raise ValueError(f"FCOSHead: expected {self.num_levels} levels, found {len(features)}")
        outputs = []
        for level, feat in enumerate(features):
            if feat.ndim != 5 or feat.shape[-1] != self.width:
                raise ValueError(
                    f"FCOSHead: expected features (B, W, L, H, {self.width}), found {feat.shape}"
                )
            cls_t = self._run_tower(self.cls_tower, feat)
            box_t = self._run_tower(self.box_tower, feat)
            box = self.box_out(box_t)
            dist = nn.relu(box[..., :6] * self.scales[level])
            outputs.append({
                "cls_logits": self.cls_out(cls_t)[..., 0],
                "box": jnp.concatenate([dist, box[..., 6:]], axis=-1),
                "centerness_logits": self.ctr_out(box_t)[..., 0],
            })
        return outputs


def flatten_outputs(outputs: Sequence[dict]):
    """Per-level head outputs -> (cls_logits (B, N), box (B, N, 8), centerness_logits (B, N)),
    levels concatenated, each in C order over (W_l, L_l, H_l) (`fcos_targets.pyramid_locations`)."""
    batch = outputs[0]["cls_logits"].shape[0]
    cat = lambda key, *tail: jnp.concatenate(  # noqa: E731
        [o[key].reshape((batch, -1) + tail) for o in outputs], axis=1)
    return cat("cls_logits"), cat("box", BOX_DIM), cat("centerness_logits")


def flatten_valid(level_masks: Sequence[jax.Array]):
    """Per-level voxel validity (B, W_l, L_l, H_l) -> (B, N) location validity."""
    return jnp.concatenate([m.reshape(m.shape[0], -1) for m in level_masks], axis=1)
