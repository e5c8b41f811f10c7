"""3D feature pyramid network (mmdetection-style FPN, convolutions and pooling made 3D).

Structure, per level ``i`` (finest first), all convolutions with a bias and no norm:

* lateral ``i``: 1^3 conv ``C_i -> out_channels``;
* top-down: from the coarsest level down, ``lateral[i-1] += nearest_upsample(lateral[i])``
  to level ``i-1``'s size (any ratio, odd sizes included);
* output ``i``: 3^3 conv ``out_channels -> out_channels`` (SAME padding) on the merged map.

``top_output_conv=False`` leaves the coarsest level as its lateral (no 3^3 conv), as in the
original FPN paper where the top level is not merged. The authors' ResNet-50 FPN has that
form: its parameter count (6,293,248 for inputs 256/512/1024/2048) is exactly four laterals
plus three output convs; their VGG19 and Swin-S FPNs have four output convs.

Inputs are ``(B, W, L, H, C_i)`` grids, fine to coarse; the outputs keep each level's
spatial size and have ``out_channels``.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfrpn_jax.models.conv3d import Conv3D


def upsample_nearest(x: jax.Array, size: Sequence[int]) -> jax.Array:
    """Nearest-neighbour resize of ``x (B, W, L, H, C)`` to spatial ``size`` (PyTorch rule).

    Output index ``o`` on an axis of input length ``n`` and output length ``m`` reads input
    ``floor(o * n / m)``; an integer ratio is a plain repeat.
    """
    for axis, m in zip((1, 2, 3), size):
        n = x.shape[axis]
        if m == n:
            continue
        if m % n == 0:
            x = jnp.repeat(x, m // n, axis=axis)
        else:
            x = jnp.take(x, (jnp.arange(m) * n) // m, axis=axis)
    return x


class FPN3D(nn.Module):
    """Feature pyramid over backbone levels (see the module docstring for the structure).

    Attributes:
      out_channels: channels of every output level (256 in the paper).
      top_output_conv: apply the 3^3 output conv on the coarsest level too.
      lowering, mixed_precision: passed to every `Conv3D`.
      dtype: computation dtype (None: inferred).
    """

    out_channels: int = 256
    top_output_conv: bool = True
    lowering: str = "auto"
    mixed_precision: bool = False
    dtype: Any = None

    @nn.compact
    def __call__(self, features: Sequence[jax.Array]) -> list[jax.Array]:
        if not features:
            raise ValueError("FPN3D: expected at least one feature level")
        for i, f in enumerate(features):
            if f.ndim != 5 or f.shape[0] != features[0].shape[0]:
                raise ValueError(f"FPN3D: level {i} must be (B, W, L, H, C) with the batch of "
                                 f"level 0, found {tuple(f.shape)}")
        conv = dict(use_bias=True, lowering=self.lowering, mixed_precision=self.mixed_precision,
                    dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform())
        laterals = [Conv3D(self.out_channels, 1, name=f"lateral{i}", **conv)(f)
                    for i, f in enumerate(features)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + upsample_nearest(laterals[i], laterals[i - 1].shape[1:4])
        top = len(laterals) - 1
        return [
            Conv3D(self.out_channels, 3, name=f"output{i}", **conv)(lat)
            if i < top or self.top_output_conv else lat
            for i, lat in enumerate(laterals)
        ]
