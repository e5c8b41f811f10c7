"""Backbones by name, and the feature extractor (backbone + FPN) that feeds the RPN heads.

Names: ``"vgg19"`` (`VGG19`, the "EF" variant), ``"resnet50"`` (`ResNet50`), ``"swin_s"``
(`SwinS`). Each backbone maps ``(B, W, L, H, C_in)`` to 4 maps at its ``feature_strides``
(4/8/16/32 voxels, or 1/2/4/8 for VGG19 with ``stem=False``) and requires W, L, H to be
multiples of the coarsest stride (pad with `nerfrpn_jax.data.batching.pad_batch`).

`FeatureExtractor` adds `FPN3D`: 4 maps of ``fpn_channels`` at the same strides. The FPN
form per backbone follows the authors' parameter counts (4 input channels):

==========  ==========  ==========================  =========
backbone    params      FPN inputs (channels)        FPN params
==========  ==========  ==========================  =========
vgg19       60,266,560  128 / 256 / 512 / 512       7,440,384
resnet50    46,220,928  256 / 512 / 1024 / 2048 [*]  6,293,248
swin_s      50,458,422  96 / 192 / 384 / 768        7,448,576
==========  ==========  ==========================  =========

[*] no 3^3 output conv on the coarsest level (``top_output_conv=False``).
"""

from __future__ import annotations

from typing import Any, Mapping

import flax.linen as nn
import jax

from nerfrpn_jax.models.fpn import FPN3D
from nerfrpn_jax.models.resnet import ResNet50
from nerfrpn_jax.models.swin import SwinS
from nerfrpn_jax.models.vgg import VGG19

BACKBONES: dict[str, type[nn.Module]] = {"vgg19": VGG19, "resnet50": ResNet50, "swin_s": SwinS}

# FPN3D options that reproduce each backbone's reference FPN.
FPN_OPTIONS: dict[str, dict[str, Any]] = {
    "vgg19": {"top_output_conv": True},
    "resnet50": {"top_output_conv": False},
    "swin_s": {"top_output_conv": True},
}


def build_backbone(name: str, /, **kwargs) -> nn.Module:
    """The backbone called ``name`` with its attributes set from ``kwargs``.

    ``kwargs`` may also hold the Flax module arguments ``name`` and ``parent``.

    Raises:
      ValueError: an unknown name, or a keyword the backbone does not have.
    """
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}")
    cls = BACKBONES[name]
    fields = set(cls.__dataclass_fields__) - {"parent", "name"}
    unknown = sorted(set(kwargs) - fields - {"parent", "name"})
    if unknown:
        raise ValueError(f"backbone {name!r} has no option(s) {unknown}; options: {sorted(fields)}")
    return cls(**kwargs)


class FeatureExtractor(nn.Module):
    """Backbone + FPN: ``(B, W, L, H, C_in)`` -> list of 4 ``(B, W/s, L/s, H/s, fpn_channels)``.

    Attributes:
      backbone_name: a key of `BACKBONES`.
      backbone_kwargs: options of that backbone (``width_mult``, ``depth_mult``, ``stem``, ...).
      fpn_channels: channels of every pyramid level (256 in the paper).
      lowering, mixed_precision: conv lowering for backbone and FPN (see `conv3d`).
      remat: rematerialise each backbone stage in the backward pass.
      dtype: computation dtype (None: inferred).

    ``strides`` (static, voxels per cell of each level) is known without initialising.
    """

    backbone_name: str = "vgg19"
    backbone_kwargs: Mapping[str, Any] = None
    fpn_channels: int = 256
    lowering: str = "auto"
    mixed_precision: bool = False
    remat: bool = False
    dtype: Any = None

    def _backbone(self, **extra) -> nn.Module:
        kwargs = dict(self.backbone_kwargs or {})
        return build_backbone(self.backbone_name, lowering=self.lowering,
                              mixed_precision=self.mixed_precision, remat=self.remat,
                              dtype=self.dtype, **kwargs, **extra)

    @property
    def strides(self) -> tuple[int, int, int, int]:
        return self._backbone(parent=None).feature_strides

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        features = self._backbone(name="backbone")(x, train)
        fpn = FPN3D(self.fpn_channels, lowering=self.lowering, mixed_precision=self.mixed_precision,
                    dtype=self.dtype, name="fpn", **FPN_OPTIONS[self.backbone_name])
        return fpn(features)
