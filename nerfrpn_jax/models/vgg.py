"""VGG19 3D backbone, the "EF" variant of NeRF-RPN.

Layer structure (``width_mult = depth_mult = 1``, ``stem=True``; every conv has a bias and is
followed by BatchNorm and ReLU, 3^3 convs use padding 1):

* stem: conv 7^3 stride 2 padding 3 ``C_in -> 64``, BN, ReLU, max-pool 3^3 stride 2 padding 1;
* stage 1: convs 64, 64, 128, 128 (no pooling)                      -> 128 channels @ stride 4;
* stage 2: 4 convs 256, then max-pool 2^3 stride 2 (ceil mode)       -> 256 @ stride 8;
* stage 3: 4 convs 512, then max-pool                                 -> 512 @ stride 16;
* stage 4: 4 convs 512, then max-pool                                 -> 512 @ stride 32.

The convs of stage ``k`` run at the resolution of stage ``k - 1``'s output and the pool comes
last (the order that gives the authors' 38 % backbone share of the 3.8 TFLOP at 160^3).
For 4 input channels this has 60,266,560 parameters (BatchNorm running statistics not
counted). ``stem=False`` drops the stem like the authors' code does for grids below 160^3:
the strides are then 1/2/4/8, stated by `feature_strides`, never changed silently.

``width_mult`` scales every width, ``depth_mult`` the number of convs per stage (stage 1
keeps its first half at the narrower width); ``remat`` recomputes the stem and each stage
in the backward pass (`remat_call`) to save memory.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax

from nerfrpn_jax.models.conv3d import Conv3D, remat_call
from nerfrpn_jax.models.padding import validate_grid

STAGE_WIDTHS = ((64, 64, 128, 128), (256,) * 4, (512,) * 4, (512,) * 4)
STEM_WIDTH = 64

_CONV_INIT = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _scaled(n: int, mult: float) -> int:
    return max(1, int(round(n * mult)))


def max_pool_ceil(x: jax.Array, window: int, stride: int) -> jax.Array:
    """Max pooling over W, L, H with PyTorch's ``ceil_mode=True`` (partial windows at the end)."""
    pads = [(0, (-(-(n - window) // stride)) * stride + window - n) for n in x.shape[1:4]]
    return nn.max_pool(x, (window,) * 3, (stride,) * 3, padding=pads)


class ConvBNReLU(nn.Module):
    """Conv3D (with bias) + BatchNorm + ReLU."""

    features: int
    kernel_size: int = 3
    strides: int = 1
    padding: int = 1
    lowering: str = "auto"
    mixed_precision: bool = False
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        x = Conv3D(self.features, self.kernel_size, self.strides, self.padding, use_bias=True,
                   lowering=self.lowering, mixed_precision=self.mixed_precision, dtype=self.dtype,
                   kernel_init=_CONV_INIT, name="conv")(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                         dtype=self.dtype, name="bn")(x)
        return nn.relu(x)


class VGGStage(nn.Module):
    """A run of `ConvBNReLU` 3^3 layers, optionally followed by a 2/2 ceil-mode max-pool."""

    widths: Sequence[int]
    pool: bool
    lowering: str = "auto"
    mixed_precision: bool = False
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        for i, width in enumerate(self.widths):
            x = ConvBNReLU(width, lowering=self.lowering, mixed_precision=self.mixed_precision,
                           dtype=self.dtype, name=f"conv{i + 1}")(x, train)
        return max_pool_ceil(x, 2, 2) if self.pool else x


class VGG19(nn.Module):
    """VGG19-EF 3D backbone: ``(B, W, L, H, C_in)`` -> 4 maps at `feature_strides`.

    Attributes:
      width_mult, depth_mult: scale widths / convs per stage (1.0 = the paper's model).
      stem: use the stride-2 7^3 stem + max-pool (strides 4/8/16/32); False gives 1/2/4/8.
      lowering, mixed_precision: passed to every `Conv3D`.
      remat: rematerialise the stem and each stage in the backward pass.
      dtype: computation dtype (None: inferred).
    """

    width_mult: float = 1.0
    depth_mult: float = 1.0
    stem: bool = True
    lowering: str = "auto"
    mixed_precision: bool = False
    remat: bool = False
    dtype: Any = None

    @property
    def feature_strides(self) -> tuple[int, int, int, int]:
        return (4, 8, 16, 32) if self.stem else (1, 2, 4, 8)

    def stage_widths(self) -> list[tuple[int, ...]]:
        """Per stage, the output width of each conv after `width_mult` / `depth_mult`."""
        plans = []
        for widths in STAGE_WIDTHS:
            n = _scaled(len(widths), self.depth_mult)
            # keep the stage's last width; stage 1 keeps its narrow first half
            narrow, wide = widths[0], widths[-1]
            plans.append(tuple(_scaled(narrow if i < n // 2 else wide, self.width_mult)
                               for i in range(n)))
        return plans

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        validate_grid(x, self.feature_strides[-1], "VGG19")
        conv = dict(lowering=self.lowering, mixed_precision=self.mixed_precision, dtype=self.dtype)
        call = (lambda block, x: remat_call(block, train, x)) if self.remat else (
            lambda block, x: block(x, train))
        if self.stem:
            x = call(ConvBNReLU(_scaled(STEM_WIDTH, self.width_mult), 7, 2, 3, name="stem", **conv), x)
            x = nn.max_pool(x, (3, 3, 3), (2, 2, 2), padding=((1, 1),) * 3)
        features = []
        for i, widths in enumerate(self.stage_widths()):
            x = call(VGGStage(widths, pool=i > 0, name=f"stage{i + 1}", **conv), x)
            features.append(x)
        return features
