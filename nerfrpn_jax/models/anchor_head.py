"""The anchor-based 3D RPN head (paper Sec. 3.3, Fig. 3a).

Shared across pyramid levels: ``num_convs`` x (conv 3^3, width -> width, + ReLU), then two
1^3 convolutions to ``A`` objectness logits and ``A x 8`` midpoint-offset deltas per cell
(`box_coder`). All kernels are initialised N(0, 0.01), biases 0. With width 256, 4 convs and
13 anchors the head has exactly 7,108,981 parameters.

Output per level (a dict): ``logits`` (B, W_l, L_l, H_l, A) and ``deltas``
(B, W_l, L_l, H_l, A, 8); the anchor axis matches `anchors.level_anchors`' order.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfrpn_jax.models.box_coder import NUM_DELTAS
from nerfrpn_jax.models.conv3d import Conv3D

_INIT = nn.initializers.normal(stddev=0.01)


class AnchorHead(nn.Module):
    """Anchor RPN head over a list of (B, W_l, L_l, H_l, width) feature maps.

    Attributes:
      width: channels of the tower (must equal the FPN's channels; 256 in the paper).
      num_anchors: anchors per cell (13).
      num_convs: tower depth k (paper: 2 or 4; 4 here by default).
      lowering, mixed_precision: passed to every `Conv3D`.
    """

    width: int = 256
    num_anchors: int = 13
    num_convs: int = 4
    lowering: str = "auto"
    mixed_precision: bool = False

    def setup(self):
        conv = dict(lowering=self.lowering, mixed_precision=self.mixed_precision,
                    kernel_init=_INIT, bias_init=nn.initializers.zeros_init())
        self.tower = [Conv3D(self.width, (3, 3, 3), name=f"tower_{i}", **conv)
                      for i in range(self.num_convs)]
        self.cls = Conv3D(self.num_anchors, (1, 1, 1), name="cls_logits", **conv)
        self.box = Conv3D(self.num_anchors * NUM_DELTAS, (1, 1, 1), name="bbox_pred", **conv)

    def __call__(self, features: Sequence[jax.Array]) -> list[dict]:
        outputs = []
        for feat in features:
            if feat.ndim != 5 or feat.shape[-1] != self.width:
                raise ValueError(
                    f"AnchorHead: expected features (B, W, L, H, {self.width}), found {feat.shape}"
                )
            x = feat
            for conv in self.tower:
                x = nn.relu(conv(x))
            deltas = self.box(x)
            outputs.append({
                "logits": self.cls(x),
                "deltas": deltas.reshape(deltas.shape[:-1] + (self.num_anchors, NUM_DELTAS)),
            })
        return outputs


def flatten_outputs(outputs: Sequence[dict]):
    """Per-level head outputs -> (logits (B, N), deltas (B, N, 8)), levels concatenated in
    the order of `anchors.pyramid_anchors`."""
    batch = outputs[0]["logits"].shape[0]
    logits = jnp.concatenate([o["logits"].reshape(batch, -1) for o in outputs], axis=1)
    deltas = jnp.concatenate([o["deltas"].reshape(batch, -1, NUM_DELTAS) for o in outputs], axis=1)
    return logits, deltas


def flatten_valid(level_masks: Sequence[jax.Array], num_anchors: int):
    """Per-level voxel validity (B, W_l, L_l, H_l) -> (B, N) anchor validity."""
    return jnp.concatenate(
        [jnp.repeat(m.reshape(m.shape[0], -1), num_anchors, axis=1) for m in level_masks], axis=1)
