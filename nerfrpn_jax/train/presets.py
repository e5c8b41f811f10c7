"""The config schema of `nerfrpn train`: named dataset presets and the check of a config.

The values live in the config files (configs/*.py, the paper's shared ones in
configs/paper_defaults.py); the package holds what a config must contain (`SCHEMA`, checked
by `check_config`) and the dataset presets a config file takes by name
(``configs/NAME.py:PRESET`` calls ``get_config(PRESET)``, which uses `data_config`).

Dataset presets (``config.data``; the data in the released layout, boxes in voxels):

==========  =======  =========  ======================================================
preset      max_res  density    notes
==========  =======  =========  ======================================================
front3d     160      ngp_exp    instant-ngp grids, alpha = 1 - exp(-exp(s) / 100)
hypersim    200      alpha      densities stored as alpha already
scannet     256      relu       alpha = 1 - exp(-relu(s) / 100)
synth       64       (file)     ``nerfrpn data synth`` output, records ``alpha``
==========  =======  =========  ======================================================

``max_res`` is the grids' longest side: training warns when the data's differs (a preset that
does not match the data; the batch shape itself is computed from the data). An empty
``density`` uses the convention recorded in each file.
"""

from __future__ import annotations

import ml_collections
from ml_collections import config_dict

HEADS = ("fcos", "anchor")
BACKBONES = ("vgg19", "resnet50", "swin_s")

DATASET_PRESETS = {
    "front3d": dict(max_res=160, density="ngp_exp"),
    "hypersim": dict(max_res=200, density="alpha"),
    "scannet": dict(max_res=256, density="relu"),
    "synth": dict(max_res=64, density=""),
}


def data_config(preset: str) -> ml_collections.ConfigDict:
    """``config.data`` for a dataset preset."""
    if preset not in DATASET_PRESETS:
        raise ValueError(f"unknown dataset preset {preset!r}; choose one of {', '.join(DATASET_PRESETS)}")
    p = DATASET_PRESETS[preset]
    return ml_collections.ConfigDict(dict(
        preset=preset,
        root="",  # dataset directory (features/, obb/, ...): --config.data.root=DIR
        split_file="",  # "" = the only *_split.npz in root
        train_split="train",
        eval_split="val",
        density=p["density"],  # "" = as recorded in each features file
        max_res=p["max_res"],  # voxels on the grids' longest side (checked; batch shapes come from the data)
        pad_multiple=32,  # pad every axis to a multiple of the coarsest stride
        pad_shape=config_dict.placeholder(tuple),  # fixed (W, L, H) instead of the split's maximum
        max_boxes=0,  # box capacity per scene; 0 = the split's maximum
        shuffle_seed=0,  # data order: epoch e uses permutation seeded (shuffle_seed, e)
        cache_scenes=0,  # scenes kept in host memory (0 = reload every time)
        prefetch=2,  # batches loaded ahead
        workers=2,  # loader threads
    ))


# Every group of a training config and the keys it must hold (``model.backbone_kwargs`` is
# the backbone's own keyword arguments; any other key is allowed and ignored).
SCHEMA = {
    "": ("name", "seed"),
    "data": ("preset", "root", "split_file", "train_split", "eval_split", "density", "max_res",
             "pad_multiple", "pad_shape", "max_boxes", "shuffle_seed", "cache_scenes", "prefetch", "workers"),
    "augment": ("enabled", "p_flip", "p_rot90", "p_rotate", "max_angle_deg", "scale_min", "scale_max"),
    "model": ("head", "backbone", "backbone_kwargs", "fpn_channels", "head_convs", "lowering",
              "mixed_precision", "remat"),
    "fcos": ("size_ranges", "center_radius", "focal_alpha", "focal_gamma", "reg_loss", "reg_weight",
             "offset_weight", "offset_seam_yaw_deg"),
    "anchor": ("sizes", "pos_iou", "neg_iou", "num_samples", "positive_fraction", "reg_loss",
               "smooth_l1_beta", "reg_weight"),
    "postprocess": ("pre_nms_top_k", "post_nms_top_k", "nms_iou", "min_size", "score_threshold"),
    "optim": ("lr", "weight_decay", "b1", "b2", "eps", "schedule", "warmup_fraction", "div_factor",
              "final_div_factor", "grad_clip_norm"),
    "train": ("num_epochs", "num_steps", "batch_size", "log_every_steps", "checkpoint_every_steps",
              "keep_checkpoints", "max_consecutive_nonfinite", "init_from"),
    "eval": ("every_epochs", "at_end", "batch_per_device", "top_ks", "iou_thresholds", "best_metric"),
}


# The optional second stage (``config.rcnn``, configs/rcnn_*.py): when present and enabled it
# must hold these keys (`nerfrpn_jax.models.two_stage.SecondStageConfig` fields + ``enabled``);
# ``roi_geometry`` is optional (its default is the paper's head, and run configs written
# before it existed keep loading).
RCNN_SCHEMA = ("enabled", "num_rois", "roi_nms_iou", "output_size", "sampling_ratio", "pool", "enlarge",
               "level_mode", "head_convs", "conv_width", "categories", "fg_iou", "num_samples",
               "positive_fraction", "box_weight", "category_weight", "score_threshold", "nms_iou",
               "max_detections", "refine", "freeze_rpn", "rpn_loss_weight")


def check_config(config) -> None:
    """Raises ValueError naming every `SCHEMA` key the config lacks (and `RCNN_SCHEMA` key of an
    enabled ``rcnn`` group), or an unknown head, backbone or dataset preset."""
    missing = []
    rcnn = config.get("rcnn")
    if rcnn is not None and rcnn.get("enabled", False):
        missing += [f"rcnn.{k}" for k in RCNN_SCHEMA if k not in rcnn]
    for group, keys in SCHEMA.items():
        node = config.get(group) if group else config
        if node is None:
            missing.append(group)
            continue
        missing += [f"{group}.{k}" if group else k for k in keys if k not in node]
    if missing:
        raise ValueError(f"the config lacks {', '.join(missing)} (schema: nerfrpn_jax.train.presets.SCHEMA)")
    if config.model.head not in HEADS:
        raise ValueError(f"unknown head {config.model.head!r}; choose one of {', '.join(HEADS)}")
    if config.model.backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {config.model.backbone!r}; choose one of {', '.join(BACKBONES)}")
    if config.data.preset not in DATASET_PRESETS:
        raise ValueError(f"unknown dataset preset {config.data.preset!r}; choose one of "
                         f"{', '.join(DATASET_PRESETS)}")
