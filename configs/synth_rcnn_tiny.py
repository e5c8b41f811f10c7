r"""CPU-sized second stage on top of the shipped RPN (configs/synth_fcos_tiny.py's network, the
shipped config's RoI NMS 0.3), with the synthetic rooms' 15 categories:

  nerfrpn data synth --out data/synth --num-scenes 160 --seed 0 --max-res 64 --corrupt nerf
  nerfrpn train --config configs/synth_rcnn_tiny.py --workdir runs/rcnn --config.data.root=data/synth

Starts from the shipped checkpoint (``train.init_from="shipped"``: the shipped two-stage model,
whose second stage was trained from its RPN with this config) with the RPN frozen; 300 RoIs
(the shipped RPN's top-k), 128 sampled per scene, a 2-conv head of width 64 and, beyond the
paper, the RoI's log sizes beside its flattened features, a 16-channel branch on the input grid
sampled in each RoI (``rcnn.grid_width``), two jittered copies of every GT box among the
training RoIs (``rcnn.jitter_gt``), the yaw delta's loss weighted 4 (``rcnn.yaw_weight``) and,
at test time, 4 passes of the head, each on the boxes the last one refined (``rcnn.refine_steps``),
passes 2-4 on the first pass's 150 best RoIs only (``rcnn.refine_top_k``; README, "Second
stage"). The optimizer is the paper's AdamW with weight decay 1e-4, but a peak lr of 5e-4
(one-cycle): the CPU run is ~1,000 steps, not the paper's fine-tuning epochs.
"""

import rcnn_defaults
import synth_fcos_tiny

from nerfrpn_jax.data.synth import CATEGORIES


def get_config():
    c = synth_fcos_tiny.get_config()
    c.name = "synth_rcnn_tiny"
    c.postprocess.nms_iou = 0.3  # as the shipped config
    c.rcnn = rcnn_defaults.rcnn_config(CATEGORIES)
    c.rcnn.num_rois = 300
    c.rcnn.num_samples = 128
    c.rcnn.conv_width = 64
    c.rcnn.roi_geometry = True
    c.rcnn.grid_width = 16
    c.rcnn.jitter_gt = 2
    c.rcnn.yaw_weight = 4.0
    c.rcnn.refine_steps = 4
    c.rcnn.refine_top_k = 150
    c.train.init_from = "shipped"
    c.train.num_steps = 1000
    c.train.checkpoint_every_steps = 50
    c.eval.every_epochs = 0
    c.eval.best_metric = "ap_50"
    c.optim.lr = 5e-4
    c.optim.weight_decay = 1e-4
    return c
