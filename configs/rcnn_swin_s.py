"""Two-stage NeRF-RPN: the anchor-free RPN on Swin-S (configs/fcos_swin_s.py, the paper's
second-stage backbone) + the second stage (configs/rcnn_defaults.py), fine-tuned with the
paper's AdamW lr 1e-4, weight decay 1e-4, starting from a trained RPN:

  nerfrpn train --config configs/rcnn_swin_s.py --workdir runs/rcnn_swin_s --config.data.root=DATA \
      --config.train.init_from=runs/fcos_swin_s

``--config.rcnn.freeze_rpn=False`` fine-tunes the extractor and RPN head too; categories need a
vocabulary (``--config.rcnn.categories``), e.g. the synthetic rooms' 15 (synth_rcnn_tiny.py).
"""

import fcos_swin_s
import rcnn_defaults


def get_config(preset: str = "front3d"):
    c = fcos_swin_s.get_config(preset)
    c.name = "rcnn_swin_s"
    c.rcnn = rcnn_defaults.rcnn_config()
    rcnn_defaults.stage2_optim(c)
    c.eval.best_metric = "ap_50"
    return c
