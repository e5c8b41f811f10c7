"""The NeRF-RPN detector: feature extractor (backbone + FPN) + an RPN head, and its pure
loss / predict functions.

* `DetectorConfig` holds every static choice (network, targets, losses, post-processing);
  its defaults are the paper's 3D-FRONT settings (VGG19, 256 channels, anchor-free head,
  NMS 0.1). `build_detector` makes a `Detector` from a config, a plain dict / ml_collections
  ``ConfigDict`` and keyword overrides.
* ``Detector.apply(variables, grid, train)`` returns the head's raw per-level outputs
  (`anchor_head.AnchorHead` / `fcos_head.FCOSHead` dicts), nothing decoded.
* `loss_fn(detector, params, state, batch, key)` -> ``(loss, (metrics, new_state))`` and
  `predict(detector, variables, batch)` -> proposals (`postprocess`) are pure functions of
  arrays; wrap them in ``jax.jit`` with the detector bound (``functools.partial``).

Batches are dicts as `nerfrpn_jax.data.batching.Batch.arrays()` gives them: ``grid``
(B, W, L, H, C) padded at the high end to a multiple of the coarsest stride (32), ``mask``
(B, W, L, H) real voxels, ``boxes`` (B, M, 7) and ``box_mask`` (B, M) in voxels, ``sizes``
(B, 3) unpadded (W, L, H). Level validity comes from `padding.downsample_mask`. ``state`` is
the non-parameter collections of ``variables`` (BatchNorm ``batch_stats``; may be empty).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfrpn_jax.models import anchor_head, anchor_targets, anchors, box_coder, fcos_head
from nerfrpn_jax.models import fcos_targets, losses, postprocess
from nerfrpn_jax.models.backbones import FeatureExtractor
from nerfrpn_jax.models.padding import downsample_mask

HEADS = ("fcos", "anchor")


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Static settings of a detector (paper defaults; units voxels).

    Network: ``backbone`` (a `backbones.BACKBONES` name) with ``backbone_kwargs`` (a tuple of
    (key, value) pairs, e.g. ``(("width_mult", 0.125),)``), ``width`` = FPN and head channels,
    ``head`` in `HEADS`, ``head_convs`` tower depth, ``fcos_num_scales`` (None: one per level;
    5 reproduces the authors' 14,231,055 head parameters), ``fcos_num_groups`` (None:
    gcd(32, width)), ``lowering`` / ``mixed_precision`` / ``remat`` / ``dtype`` (see `conv3d`).

    Anchor head: ``anchor_sizes`` per level, ``anchor_center_offset`` (0.5 cell centre, 0.0 the
    reference's cell corner), ``anchor_normalize_volume``, matching ``pos_iou`` / ``neg_iou``,
    sampling ``num_samples`` / ``positive_fraction``, ``anchor_reg_loss`` (`losses.ANCHOR_REG_LOSSES`)
    with weight ``anchor_reg_weight`` and ``smooth_l1_beta``.

    FCOS head: ``size_ranges`` per level, ``center_radius`` (strides), ``fcos_reg_loss``
    (`losses.IOU_LOSSES`) with weight ``fcos_reg_weight``, ``focal_alpha`` / ``focal_gamma``,
    the offset term's ``fcos_offset_weight`` and ``fcos_offset_seam_yaw_deg`` (`losses.fcos_loss`).

    Both: ``snap_tol`` (`box_coder`); post-processing ``pre_nms_top_k`` (per level),
    ``post_nms_top_k``, ``nms_iou`` (paper 0.1, released scripts 0.3), ``min_size``,
    ``score_threshold``.
    """

    backbone: str = "vgg19"
    backbone_kwargs: tuple = ()
    width: int = 256
    head: str = "fcos"
    head_convs: int = 4
    fcos_num_scales: int | None = None
    fcos_num_groups: int | None = None
    lowering: str = "auto"
    mixed_precision: bool = False
    remat: bool = False
    dtype: Any = None
    anchor_sizes: tuple = anchors.PAPER_SIZES
    anchor_center_offset: float = 0.5
    anchor_normalize_volume: bool = False
    pos_iou: float = 0.35
    neg_iou: float = 0.2
    num_samples: int = 256
    positive_fraction: float = 0.5
    anchor_reg_loss: str = "smooth_l1"
    anchor_reg_weight: float = 5.0
    smooth_l1_beta: float = 1.0 / 9.0
    size_ranges: tuple = fcos_targets.PAPER_SIZE_RANGES
    center_radius: float = 1.5
    fcos_reg_loss: str = "iou"
    fcos_reg_weight: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    fcos_offset_weight: float = 0.0
    fcos_offset_seam_yaw_deg: float = 10.0
    snap_tol: float = box_coder.DEFAULT_SNAP_TOL
    pre_nms_top_k: int = 2500
    post_nms_top_k: int = 2500
    nms_iou: float = postprocess.PAPER_NMS_IOU
    min_size: float = 1e-3
    score_threshold: float = 0.0

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"DetectorConfig: head must be one of {HEADS}, found {self.head!r}")
        if self.head == "anchor" and self.anchor_reg_loss not in losses.ANCHOR_REG_LOSSES:
            raise ValueError(f"DetectorConfig: anchor_reg_loss must be one of "
                             f"{losses.ANCHOR_REG_LOSSES}, found {self.anchor_reg_loss!r}")
        if self.head == "fcos" and self.fcos_reg_loss not in losses.IOU_LOSSES:
            raise ValueError(f"DetectorConfig: fcos_reg_loss must be one of {losses.IOU_LOSSES}, "
                             f"found {self.fcos_reg_loss!r}")
        if not 0 <= self.neg_iou <= self.pos_iou <= 1:
            raise ValueError(f"DetectorConfig: need 0 <= neg_iou <= pos_iou <= 1, found "
                             f"{self.neg_iou}, {self.pos_iou}")
        if len(self.anchor_sizes) != 4 or len(self.size_ranges) != 4:
            raise ValueError("DetectorConfig: anchor_sizes and size_ranges need one entry per "
                             f"level (4), found {len(self.anchor_sizes)} and {len(self.size_ranges)}")
        object.__setattr__(self, "backbone_kwargs", _as_items(self.backbone_kwargs))
        object.__setattr__(self, "anchor_sizes", tuple(float(s) for s in self.anchor_sizes))
        object.__setattr__(self, "size_ranges",
                           tuple((float(lo), float(hi)) for lo, hi in self.size_ranges))


def _as_items(kwargs) -> tuple:
    if isinstance(kwargs, Mapping) or hasattr(kwargs, "to_dict"):
        kwargs = dict(kwargs.to_dict() if hasattr(kwargs, "to_dict") else kwargs)
        return tuple(sorted(kwargs.items()))
    return tuple((str(k), v) for k, v in kwargs)


class Detector(nn.Module):
    """FeatureExtractor + RPN head. ``__call__(grid (B, W, L, H, C), train)`` -> list of 4
    per-level raw output dicts."""

    config: DetectorConfig = DetectorConfig()

    def _extractor(self, **extra):
        c = self.config
        return FeatureExtractor(backbone_name=c.backbone, backbone_kwargs=dict(c.backbone_kwargs),
                                fpn_channels=c.width, lowering=c.lowering,
                                mixed_precision=c.mixed_precision, remat=c.remat, dtype=c.dtype,
                                **extra)

    @property
    def strides(self) -> tuple[int, ...]:
        """Voxels per cell of each pyramid level (static)."""
        return tuple(self._extractor(parent=None).strides)

    @nn.compact
    def __call__(self, grid: jax.Array, train: bool = False) -> list[dict]:
        c = self.config
        features = self._extractor(name="features")(grid, train)
        conv = dict(lowering=c.lowering, mixed_precision=c.mixed_precision)
        if c.head == "anchor":
            head = anchor_head.AnchorHead(width=c.width, num_anchors=len(anchors.anchor_ratios()),
                                          num_convs=c.head_convs, name="head", **conv)
        else:
            head = fcos_head.FCOSHead(width=c.width, num_convs=c.head_convs,
                                      num_levels=len(features), num_groups=c.fcos_num_groups,
                                      num_scales=c.fcos_num_scales, name="head", **conv)
        return head(features)


def build_detector(config: DetectorConfig | Mapping | None = None, **overrides) -> Detector:
    """A `Detector` from a `DetectorConfig`, a dict / ml_collections ConfigDict of its fields,
    or nothing (paper defaults), with keyword ``overrides`` applied last.

    Raises:
      ValueError: a key that is not a `DetectorConfig` field, or an invalid value.
    """
    if isinstance(config, DetectorConfig):
        fields = dataclasses.asdict(config)
        fields["backbone_kwargs"] = config.backbone_kwargs
    elif config is None:
        fields = {}
    else:
        fields = dict(config.to_dict() if hasattr(config, "to_dict") else config)
    fields.update(overrides)
    known = {f.name for f in dataclasses.fields(DetectorConfig)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"build_detector: unknown option(s) {unknown}; options: {sorted(known)}")
    for key in ("anchor_sizes",):
        if key in fields:
            fields[key] = tuple(fields[key])
    if "size_ranges" in fields:
        fields["size_ranges"] = tuple(tuple(r) for r in fields["size_ranges"])
    return Detector(DetectorConfig(**fields))


def _level_geometry(detector: Detector, outputs, mask):
    """Level shapes and per-level (B, W_l, L_l, H_l) validity masks."""
    key = "logits" if detector.config.head == "anchor" else "cls_logits"
    shapes = [tuple(o[key].shape[1:4]) for o in outputs]
    masks = [downsample_mask(mask, s) for s in detector.strides]
    for shape, m in zip(shapes, masks):
        if tuple(m.shape[1:]) != shape:
            raise ValueError(f"level mask {tuple(m.shape[1:])} does not match the head output "
                             f"{shape}; pad the grid to a multiple of {detector.strides[-1]}")
    return shapes, masks


def _anchors(detector: Detector, shapes):
    c = detector.config
    levels = anchors.pyramid_anchors(shapes, detector.strides, c.anchor_sizes,
                                     center_offset=c.anchor_center_offset,
                                     normalize_volume=c.anchor_normalize_volume)
    return jnp.concatenate(levels), [int(a.shape[0]) for a in levels]


def head_loss(detector: Detector, outputs, batch, key):
    """The head's objective from raw outputs: ``(loss, parts dict)``. ``key`` seeds the
    anchor sampler (unused by FCOS)."""
    c = detector.config
    shapes, masks = _level_geometry(detector, outputs, batch["mask"])
    if c.head == "anchor":
        all_anchors, _ = _anchors(detector, shapes)
        valid = anchor_head.flatten_valid(masks, len(anchors.anchor_ratios()))
        targets = anchor_targets.anchor_targets(
            key, all_anchors, valid, batch["boxes"], batch["box_mask"], pos_iou=c.pos_iou,
            neg_iou=c.neg_iou, num_samples=c.num_samples, positive_fraction=c.positive_fraction,
            snap_tol=c.snap_tol)
        logits, deltas = anchor_head.flatten_outputs(outputs)
        return losses.anchor_loss(logits, deltas, all_anchors, targets, reg_loss=c.anchor_reg_loss,
                                  reg_weight=c.anchor_reg_weight, smooth_l1_beta=c.smooth_l1_beta)
    locs, strides, ranges = fcos_targets.pyramid_locations(shapes, detector.strides, c.size_ranges)
    valid = fcos_head.flatten_valid(masks)
    targets = fcos_targets.fcos_targets(locs, strides, ranges, valid, batch["boxes"],
                                        batch["box_mask"], center_radius=c.center_radius,
                                        snap_tol=c.snap_tol)
    cls, box, ctr = fcos_head.flatten_outputs(outputs)
    return losses.fcos_loss(cls, box, ctr, valid, targets, reg_loss=c.fcos_reg_loss,
                            reg_weight=c.fcos_reg_weight, focal_alpha=c.focal_alpha,
                            focal_gamma=c.focal_gamma, offset_weight=c.fcos_offset_weight,
                            offset_seam_yaw=math.radians(c.fcos_offset_seam_yaw_deg))


def loss_fn(detector: Detector, params, state, batch, key, train: bool = True):
    """Training objective.

    Args:
      detector: the module (static).
      params: the ``"params"`` collection; state: the other collections (dict, may be empty).
      batch: dict (module doc). key: `jax.random` key (anchor sampling).
      train: BatchNorm in training mode (batch statistics, updated running averages).

    Returns:
      ``(loss, (metrics, new_state))``: metrics holds the loss terms and ``"loss"``.
    """
    variables = {"params": params, **state}
    mutable = list(state) if train else False
    result = detector.apply(variables, batch["grid"], train, mutable=mutable)
    outputs, new_state = result if mutable else (result, state)
    loss, parts = head_loss(detector, outputs, batch, key)
    return loss, ({**parts, "loss": loss}, dict(new_state))


def proposals_from_outputs(detector: Detector, outputs, mask, sizes):
    """Post-processed proposals from the network's raw outputs (`postprocess`), so the
    network and the post-processing can be compiled and timed apart.

    Args:
      detector: the module (static). outputs: ``Detector.apply`` output (per-level dicts).
      mask: (B, W, L, H) bool real voxels of the padded grid.
      sizes: (B, 3) scene extent in voxels (W, L, H).

    Returns:
      dict of ``boxes`` (B, K, 7) voxels, ``scores`` (B, K), ``valid`` (B, K), ``levels``
      (B, K), K = ``post_nms_top_k``.
    """
    c = detector.config
    shapes, masks = _level_geometry(detector, outputs, mask)
    post = dict(pre_nms_top_k=c.pre_nms_top_k, post_nms_top_k=c.post_nms_top_k,
                nms_iou=c.nms_iou, min_size=c.min_size, score_threshold=c.score_threshold)
    sizes = jnp.asarray(sizes, jnp.float32)
    if c.head == "anchor":
        all_anchors, level_sizes = _anchors(detector, shapes)
        valid = anchor_head.flatten_valid(masks, len(anchors.anchor_ratios()))
        logits, deltas = anchor_head.flatten_outputs(outputs)
        return postprocess.anchor_proposals(logits, deltas, all_anchors, valid, sizes,
                                            level_sizes, **post)
    locs, strides, _ = fcos_targets.pyramid_locations(shapes, detector.strides, c.size_ranges)
    cls, box, ctr = fcos_head.flatten_outputs(outputs)
    return postprocess.fcos_proposals(cls, box, ctr, locs, strides, fcos_head.flatten_valid(masks),
                                      sizes, [math.prod(s) for s in shapes], **post)


def predict(detector: Detector, variables, batch):
    """Proposals for a batch (inference mode): `proposals_from_outputs` of the network
    applied to ``batch["grid"]`` with ``batch["mask"]`` and ``batch["sizes"]``."""
    outputs = detector.apply(variables, batch["grid"], False)
    return proposals_from_outputs(detector, outputs, batch["mask"], batch["sizes"])
