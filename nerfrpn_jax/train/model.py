"""The detector of a config as a `TrainableModel` (`nerfrpn_jax.models.detector`).

`detector_options(config)` maps ``config.model``, ``config.fcos``, ``config.anchor`` and
``config.postprocess`` onto `DetectorConfig` fields; `build_trainable(config)` wraps the
detector's init / loss / predict for the trainer:

* the loss runs the network in training mode with ``rngs={"dropout": ...}`` (Swin-S
  stochastic depth) and `detector.head_loss` with an independent key (anchor sampling);
* batch norm uses each device's own batch statistics and the loss is normalised per
  device, as in the authors' PyTorch DDP training; the trainer averages gradients and the
  running statistics over devices (`nerfrpn_jax.train.step`). ``axis_name`` is therefore not
  used here: the detector offers no cross-device batch norm or loss normalisation.

Two-stage configs (``config.rcnn.enabled``; `second_stage_options` maps ``config.rcnn`` onto
`nerfrpn_jax.models.two_stage.SecondStageConfig`) build a `two_stage.TwoStageDetector`: its loss
is `two_stage.loss_fn` (the batch's ``labels`` give the categories), its predictions the final
second-stage boxes. With ``rcnn.freeze_rpn`` the RPN's parameters are frozen: `trainable_mask`
marks them, and the train step zeroes their gradients and updates (`nerfrpn_jax.train.step`).
"""

from __future__ import annotations

import jax

from nerfrpn_jax.models import detector as detector_lib
from nerfrpn_jax.models import two_stage
from nerfrpn_jax.train.state import TrainableModel


def detector_options(config) -> dict:
    """`DetectorConfig` fields from an ml_collections training config."""
    m, f, a, p = config.model, config.fcos, config.anchor, config.postprocess
    return dict(
        backbone=m.backbone,
        backbone_kwargs=m.backbone_kwargs.to_dict(),
        width=m.fpn_channels,
        head=m.head,
        head_convs=m.head_convs,
        lowering=m.lowering,
        mixed_precision=m.mixed_precision,
        remat=m.remat,
        anchor_sizes=tuple(a.sizes),
        pos_iou=a.pos_iou,
        neg_iou=a.neg_iou,
        num_samples=a.num_samples,
        positive_fraction=a.positive_fraction,
        anchor_reg_loss=a.reg_loss,
        anchor_reg_weight=a.reg_weight,
        smooth_l1_beta=a.smooth_l1_beta,
        size_ranges=tuple(tuple(r) for r in f.size_ranges),
        center_radius=f.center_radius,
        fcos_reg_loss=f.reg_loss,
        fcos_reg_weight=f.reg_weight,
        focal_alpha=f.focal_alpha,
        focal_gamma=f.focal_gamma,
        fcos_offset_weight=f.get("offset_weight", 0.0),  # absent from configs saved before it
        fcos_offset_seam_yaw_deg=f.get("offset_seam_yaw_deg", 10.0),
        pre_nms_top_k=p.pre_nms_top_k,
        post_nms_top_k=p.post_nms_top_k,
        nms_iou=p.nms_iou,
        min_size=p.min_size,
        score_threshold=p.score_threshold,
    )


def is_two_stage(config) -> bool:
    """Whether a training config describes a two-stage detector (``config.rcnn.enabled``)."""
    rcnn = config.get("rcnn")
    return bool(rcnn is not None and rcnn.get("enabled", False))


def second_stage_options(config) -> dict:
    """`SecondStageConfig` fields from ``config.rcnn`` (every key but ``enabled``)."""
    options = {k: v for k, v in config.rcnn.to_dict().items() if k != "enabled"}
    options["categories"] = tuple(options.get("categories") or ())
    return options


def category_names(config) -> tuple[str, ...]:
    """The config's category vocabulary (ids 1..K in order; background is 0); () without one."""
    return tuple(second_stage_options(config)["categories"]) if is_two_stage(config) else ()


def build_model(config):
    """The config's network: a `Detector`, or a `TwoStageDetector` for a two-stage config."""
    if is_two_stage(config):
        return two_stage.build_two_stage(detector_options(config), second_stage_options(config))
    return detector_lib.build_detector(detector_options(config))


def trainable_mask(config, params):
    """A pytree of bools like ``params`` (True = trained), or None when everything trains:
    a two-stage config with ``rcnn.freeze_rpn`` trains only the ``rcnn`` subtree."""
    if not (is_two_stage(config) and config.rcnn.freeze_rpn):
        return None
    return {k: jax.tree.map(lambda _, t=(k == "rcnn"): t, v) for k, v in params.items()}


def build_trainable(config) -> TrainableModel:
    """The config's detector as a `TrainableModel` (module docstring)."""
    if is_two_stage(config):
        return _two_stage_trainable(config)
    detector = detector_lib.build_detector(detector_options(config))

    def init(key, batch):
        variables = dict(detector.init(key, batch["grid"], False))
        params = variables.pop("params")
        return params, variables

    def loss(params, model_state, batch, key, axis_name):
        del axis_name  # per-device statistics and normalisation (module docstring)
        sample_key, dropout_key = jax.random.split(key)
        mutable = list(model_state) or False
        result = detector.apply({"params": params, **model_state}, batch["grid"], True, mutable=mutable,
                                rngs={"dropout": dropout_key})
        outputs, new_state = result if mutable else (result, model_state)
        value, parts = detector_lib.head_loss(detector, outputs, batch, sample_key)
        return value, (dict(parts), dict(new_state))

    def predict(params, model_state, batch):
        return detector_lib.predict(detector, {"params": params, **model_state}, batch)

    c = config.model
    description = (f"{c.head} RPN on {c.backbone} (backbone {dict(c.backbone_kwargs)}, FPN {c.fpn_channels}, "
                   f"head convs {c.head_convs}, strides {detector.strides})")
    return TrainableModel(init=init, loss=loss, predict=predict, description=description)


def _two_stage_trainable(config) -> TrainableModel:
    model = build_model(config)

    def init(key, batch):
        variables = dict(model.init(key, batch["grid"], False))
        params = variables.pop("params")
        return params, variables

    def loss(params, model_state, batch, key, axis_name):
        del axis_name  # per-device statistics and normalisation (module docstring)
        sample_key, dropout_key = jax.random.split(key)
        value, (parts, new_state) = two_stage.loss_fn(model, params, model_state, batch, sample_key,
                                                      rngs={"dropout": dropout_key})
        return value, (parts, new_state)

    def predict(params, model_state, batch):
        return two_stage.predict(model, {"params": params, **model_state}, batch)

    c, s = config.model, model.second
    description = (f"two-stage {c.head} RPN on {c.backbone} (FPN {c.fpn_channels}, strides "
                   f"{model.strides}) + RCNN head ({s.num_rois} RoIs at NMS {s.roi_nms_iou}, "
                   f"{s.output_size}^3 {s.pool} pool, {s.head_convs} convs, "
                   f"{'RoI sizes, ' if s.roi_geometry else ''}"
                   f"{s.num_categories} "
                   f"categories, RPN {'frozen' if s.freeze_rpn else 'fine-tuned'})")
    return TrainableModel(init=init, loss=loss, predict=predict, description=description)
