"""The paper's training hyperparameters, shared by configs/*.py (not a config itself).

Every value of the released training scripts (reference notes, section 8); where the paper
and the scripts differ both are noted and the paper's is used (NMS IoU 0.1; the scripts use
0.3). `base_config(preset)` holds all but the network variant (``name``, ``model.head``,
``model.backbone``, ``model.backbone_kwargs``), which each config file states. The dataset
group ``data`` comes from the package's named dataset presets
(`nerfrpn_jax.train.presets.data_config`: front3d, hypersim, scannet, synth), and the
package checks the finished config (`nerfrpn_jax.train.presets.check_config`).
"""

import math

import ml_collections

from nerfrpn_jax.train.presets import data_config


def base_config(preset: str = "front3d") -> ml_collections.ConfigDict:
    """The paper's hyperparameters on dataset ``preset``, without the network variant."""
    c = ml_collections.ConfigDict()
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

    # head, backbone and backbone_kwargs: set by each config file
    c.model = ml_collections.ConfigDict(dict(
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
        offset_weight=0.0,  # smooth-L1 on the midpoint offsets of rotated GTs (0: the paper's loss)
        offset_seam_yaw_deg=10.0,  # GTs this close to an axis may match either axis-aligned corner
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
        tta="none",  # test time only (nerfrpn detect / eval): "flips" fuses 4 mirrored views
        tta_fuse_iou=0.45,  # IoU above which the views' boxes are fused (models/tta.py)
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
