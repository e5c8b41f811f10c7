"""The paper's second-stage settings, shared by configs/rcnn_*.py and synth_rcnn_tiny.py (not a
config itself).

Paper supplement / reference notes section 9: RoIs = the RPN's top 2,500 after NMS 0.3, enlarged
x1.2, max-pooled to 3^3 from the FPN level the RoI's size selects, optional 2 x (conv 3^3 + ReLU),
256 sampled RoIs per scene with foreground fraction 0.5 and foreground IoU >= 0.25, lambda = 5;
at test time score >= 0.5 then NMS 0.1; fine-tuning with AdamW lr 1e-4, weight decay 1e-4.
Beyond the paper: ``categories`` (K names; ids 1..K, background 0) add a K + 1-way output;
``roi_geometry`` and ``grid_width`` (`nerfrpn_jax.models.rcnn_head.RCNNHead`) and ``jitter_gt``
(`nerfrpn_jax.models.rcnn_targets`) are off here, ``yaw_weight`` (`rcnn_losses`) is 1.
"""

import ml_collections


def rcnn_config(categories=()) -> ml_collections.ConfigDict:
    """``config.rcnn`` (`nerfrpn_jax.models.two_stage.SecondStageConfig` fields + ``enabled``)."""
    return ml_collections.ConfigDict(dict(
        enabled=True,
        num_rois=2500,  # RPN proposals kept as RoIs
        roi_nms_iou=0.3,  # NMS of the RoIs (the released scripts' value)
        output_size=3,  # bins per axis
        sampling_ratio=2,  # samples per bin per axis (trilinear)
        pool="max",
        enlarge=1.2,
        level_mode="size",  # FPN level by RoI size ("all": every level)
        head_convs=2,  # 0 or 2 x (conv 3^3 + ReLU)
        conv_width=256,
        roi_geometry=False,  # beyond the paper: the RoI's log sizes beside its pooled features
        grid_width=0,  # beyond the paper: > 0 adds a branch on the input grid sampled in each RoI
        grid_pool_size=8,  # its bins per axis
        grid_enlarge=1.5,  # its RoI enlargement
        categories=tuple(categories),  # the fixed vocabulary, ids 1..K
        fg_iou=0.25,
        num_samples=256,
        positive_fraction=0.5,
        jitter_gt=0,  # beyond the paper: jittered copies of each GT appended to the RoIs
        jitter_yaw_deg=45.0,  # their yaw perturbation, up to +-this
        box_weight=5.0,  # lambda
        yaw_weight=1.0,  # beyond the paper: the yaw delta's share of the box term (1: plain sum)
        category_weight=1.0,
        score_threshold=0.5,  # test time
        nms_iou=0.1,  # test time
        max_detections=ml_collections.config_dict.placeholder(int),  # None: num_rois
        refine=True,  # False: objectness re-scoring of the RoIs only
        refine_steps=1,  # beyond the paper: passes of the head, each on the last one's boxes (test time)
        refine_top_k=ml_collections.config_dict.placeholder(int),  # passes 2.. on the first's top k; None: all
        freeze_rpn=True,  # stop_gradient + masked updates of the extractor and RPN head
        rpn_loss_weight=1.0,  # when the RPN is fine-tuned
    ))


def stage2_optim(c) -> None:
    """The paper's fine-tuning optimizer (AdamW lr 1e-4, weight decay 1e-4) on config ``c``."""
    c.optim.lr = 1e-4
    c.optim.weight_decay = 1e-4
