"""Default configs shared by configs/*.py: the paper's hyperparameters and dataset presets.

`paper_config(head, backbone, preset)` returns the full ml_collections config of one paper
variant ({anchor, fcos} x {vgg19, resnet50, swin_s}) with every training hyperparameter of
the released scripts (reference notes, section 8) as its default; `cpu_config` shrinks one
to a size a 2-core CPU trains in minutes (the synthetic benchmark).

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
``density`` uses the convention recorded in each file. Where the paper and the
released scripts differ both values are noted and the paper's is the default (NMS IoU 0.1;
the released scripts use 0.3).
"""

from __future__ import annotations

import math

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


def paper_config(head: str, backbone: str, preset: str = "front3d") -> ml_collections.ConfigDict:
    """The paper variant ``head`` x ``backbone`` on dataset ``preset`` (module docstring)."""
    if head not in HEADS:
        raise ValueError(f"unknown head {head!r}; choose one of {', '.join(HEADS)}")
    if backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {backbone!r}; choose one of {', '.join(BACKBONES)}")
    c = ml_collections.ConfigDict()
    c.name = f"{head}_{backbone}"
    c.seed = 0  # parameter initialisation and the augmentation / dropout stream

    c.data = data_config(preset)

    c.augment = ml_collections.ConfigDict(dict(
        enabled=True,
        p_flip=0.5,  # each of flip x, flip y
        p_rot90=0.5,  # rot90 about z (batches are then padded square in W, L)
        p_rotate=0.5,  # small rotation + scale about the grid centre
        max_angle_deg=10.0,  # U(-pi/18, pi/18)
        scale_min=0.9,
        scale_max=1.1,
    ))

    backbone_kwargs = dict(width_mult=1.0, depth_mult=1.0)
    if backbone == "vgg19":
        # stride-2 stem: strides 4/8/16/32 (the reference drops it below 160^3, we never do silently)
        backbone_kwargs["stem"] = True
    if backbone == "swin_s":
        backbone_kwargs["drop_path_rate"] = 0.1
    c.model = ml_collections.ConfigDict(dict(
        head=head,
        backbone=backbone,
        backbone_kwargs=backbone_kwargs,
        fpn_channels=256,
        head_convs=4,
        lowering="auto",  # conv lowering (nerfrpn_jax.models.conv3d)
        mixed_precision=False,  # bf16 operands, f32 accumulation
        remat=False,  # rematerialise backbone stages in the backward pass
    ))

    c.fcos = ml_collections.ConfigDict(dict(
        size_ranges=((-1.0, 16.0), (16.0, 32.0), (32.0, 64.0), (64.0, math.inf)),  # voxels, max distance
        center_radius=1.5,  # strides
        focal_alpha=0.25,
        focal_gamma=2.0,
        reg_loss="iou",  # -log((I + 1) / (U + 1)) on rotated 3D boxes
        reg_weight=1.0,  # lambda of paper eq. 6
        offset_weight=0.0,  # smooth-L1 on the midpoint offsets of rotated GTs (0: paper)
        offset_min_yaw_deg=5.0,  # a GT is rotated when its yaw is farther than this from the axes
    ))
    c.anchor = ml_collections.ConfigDict(dict(
        sizes=(8.0, 16.0, 32.0, 64.0),  # voxels, one per level
        pos_iou=0.35,
        neg_iou=0.2,
        num_samples=256,  # anchors sampled per scene
        positive_fraction=0.5,
        reg_loss="smooth_l1",
        smooth_l1_beta=1.0 / 9.0,
        reg_weight=5.0,  # lambda of paper eq. 3
    ))
    c.postprocess = ml_collections.ConfigDict(dict(
        pre_nms_top_k=2500,  # per level
        post_nms_top_k=2500,
        nms_iou=0.1,  # paper; the released scripts use 0.3
        min_size=1e-3,  # voxels
        score_threshold=0.0,
    ))

    c.optim = ml_collections.ConfigDict(dict(
        lr=3e-4,  # peak of the one-cycle schedule
        weight_decay=1e-3,
        b1=0.9,
        b2=0.999,
        eps=1e-8,
        schedule="one_cycle",  # or "constant"
        warmup_fraction=0.3,
        div_factor=25.0,  # start lr = lr / 25
        final_div_factor=1e4,  # end lr = start lr / 1e4 (PyTorch OneCycleLR)
        grad_clip_norm=0.1,  # global L2 norm; <= 0 disables
    ))

    c.train = ml_collections.ConfigDict(dict(
        num_epochs=200,
        num_steps=0,  # > 0 overrides num_epochs
        batch_size=8,  # global, split over all devices of all processes
        log_every_steps=10,
        checkpoint_every_steps=200,
        keep_checkpoints=2,
        max_consecutive_nonfinite=5,  # stop the run after this many skipped steps in a row
        # warm start: parameters and batch-norm statistics of a detector checkpoint (a workdir,
        # a checkpoints/{best,latest}/<step> folder, or "shipped"); fresh optimizer, step 0
        init_from="",
    ))

    c.eval = ml_collections.ConfigDict(dict(
        every_epochs=10,  # 0 = no periodic evaluation
        at_end=True,
        batch_per_device=1,
        top_ks=(300, 1000, 2500),
        iou_thresholds=(0.25, 0.5),
        best_metric="recall_50",
    ))
    return c


def cpu_config(head: str = "fcos", backbone: str = "vgg19") -> ml_collections.ConfigDict:
    """A CPU-sized variant for the synthetic benchmark: narrow and shallow backbone, 64^3 data,
    batch 2, short schedule, few proposals. Architecture and losses are the paper's."""
    c = paper_config(head, backbone, "synth")
    c.name = f"synth_{head}_{backbone}_tiny"
    c.model.backbone_kwargs.width_mult = 0.125
    c.model.backbone_kwargs.depth_mult = 0.5
    c.model.fpn_channels = 32
    c.model.head_convs = 2
    c.data.cache_scenes = 256
    c.train.batch_size = 2
    c.train.num_epochs = 0
    c.train.num_steps = 200
    c.train.log_every_steps = 10
    c.train.checkpoint_every_steps = 50
    c.eval.every_epochs = 5
    c.eval.top_ks = (50, 100, 300)
    c.postprocess.pre_nms_top_k = 300
    c.postprocess.post_nms_top_k = 300
    c.anchor.num_samples = 64
    return c
