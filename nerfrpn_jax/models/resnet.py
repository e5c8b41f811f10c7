"""ResNet-50 3D backbone (bottleneck blocks [3, 4, 6, 3], torchvision "v1.5" layout).

Layer structure (``width_mult = depth_mult = 1``; no conv has a bias, every conv is followed
by BatchNorm):

* stem: conv 7^3 stride 2 padding 3 ``C_in -> 64``, BN, ReLU, max-pool 3^3 stride 2 padding 1;
* stages 1-4 with ``planes`` 64/128/256/512 and 3/4/6/3 bottlenecks; output ``4 * planes``
  channels = 256 @ stride 4, 512 @ 8, 1024 @ 16, 2048 @ 32;
* bottleneck: 1^3 conv ``-> planes``, BN, ReLU; 3^3 conv ``planes -> planes`` (stride 2 in
  the first block of stages 2-4, padding 1), BN, ReLU; 1^3 conv ``-> 4 * planes``, BN;
  plus the shortcut (first block of each stage: 1^3 conv with the block's stride + BN);
  ReLU after the sum.

For 4 input channels this has 46,220,928 parameters (BatchNorm running statistics not
counted). ``width_mult`` scales the widths, ``depth_mult`` the blocks per stage, ``remat``
recomputes the stem and each stage in the backward pass (`remat_call`).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax

from nerfrpn_jax.models.conv3d import Conv3D, remat_call
from nerfrpn_jax.models.padding import validate_grid

BLOCKS = (3, 4, 6, 3)
PLANES = (64, 128, 256, 512)
EXPANSION = 4
STEM_WIDTH = 64

_CONV_INIT = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _scaled(n: int, mult: float) -> int:
    return max(1, int(round(n * mult)))


class Stem(nn.Module):
    """Conv 7^3 stride 2 padding 3 (no bias), BN, ReLU, max-pool 3^3 stride 2 padding 1."""

    features: int
    lowering: str = "auto"
    mixed_precision: bool = False
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        x = Conv3D(self.features, 7, 2, 3, use_bias=False, kernel_init=_CONV_INIT, lowering=self.lowering,
                   mixed_precision=self.mixed_precision, dtype=self.dtype, name="conv")(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                         dtype=self.dtype, name="bn")(x)
        return nn.max_pool(nn.relu(x), (3, 3, 3), (2, 2, 2), padding=((1, 1),) * 3)


class Bottleneck(nn.Module):
    """1^3 -> 3^3 (strided) -> 1^3 bottleneck with a projection shortcut when ``project``."""

    planes: int
    strides: int = 1
    project: bool = False
    lowering: str = "auto"
    mixed_precision: bool = False
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        def conv(features, kernel, strides, padding, name):
            return Conv3D(features, kernel, strides, padding, use_bias=False,
                          lowering=self.lowering, mixed_precision=self.mixed_precision,
                          dtype=self.dtype, kernel_init=_CONV_INIT, name=name)

        def bn(name):
            return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                                dtype=self.dtype, name=name)

        y = nn.relu(bn("bn1")(conv(self.planes, 1, 1, 0, "conv1")(x)))
        y = nn.relu(bn("bn2")(conv(self.planes, 3, self.strides, 1, "conv2")(y)))
        y = bn("bn3")(conv(self.planes * EXPANSION, 1, 1, 0, "conv3")(y))
        if self.project:
            x = bn("shortcut_bn")(conv(self.planes * EXPANSION, 1, self.strides, 0, "shortcut")(x))
        return nn.relu(x + y)


class ResNetStage(nn.Module):
    """``blocks`` bottlenecks; the first has the stage's stride and the projection shortcut."""

    planes: int
    blocks: int
    strides: int
    lowering: str = "auto"
    mixed_precision: bool = False
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        for i in range(self.blocks):
            x = Bottleneck(self.planes, self.strides if i == 0 else 1, project=i == 0,
                           lowering=self.lowering, mixed_precision=self.mixed_precision,
                           dtype=self.dtype, name=f"block{i + 1}")(x, train)
        return x


class ResNet50(nn.Module):
    """ResNet-50 3D backbone: ``(B, W, L, H, C_in)`` -> 4 maps at strides 4/8/16/32.

    Attributes:
      width_mult, depth_mult: scale widths / blocks per stage (1.0 = the paper's model).
      lowering, mixed_precision: passed to every `Conv3D`.
      remat: rematerialise the stem and each stage in the backward pass.
      dtype: computation dtype (None: inferred).
    """

    width_mult: float = 1.0
    depth_mult: float = 1.0
    lowering: str = "auto"
    mixed_precision: bool = False
    remat: bool = False
    dtype: Any = None

    @property
    def feature_strides(self) -> tuple[int, int, int, int]:
        return (4, 8, 16, 32)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        validate_grid(x, self.feature_strides[-1], "ResNet50")
        conv = dict(lowering=self.lowering, mixed_precision=self.mixed_precision, dtype=self.dtype)
        call = (lambda block, x: remat_call(block, train, x)) if self.remat else (
            lambda block, x: block(x, train))
        x = call(Stem(_scaled(STEM_WIDTH, self.width_mult), name="stem", **conv), x)
        features = []
        for i, (planes, blocks) in enumerate(zip(PLANES, BLOCKS)):
            x = call(ResNetStage(_scaled(planes, self.width_mult), _scaled(blocks, self.depth_mult),
                                 1 if i == 0 else 2, name=f"stage{i + 1}", **conv), x)
            features.append(x)
        return features
