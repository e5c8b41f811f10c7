"""Two-stage NeRF-RPN on the paper's anchor-free VGG19 RPN (configs/fcos_vgg19.py) + the second
stage (configs/rcnn_defaults.py), fine-tuned with AdamW lr 1e-4, weight decay 1e-4:

  nerfrpn train --config configs/rcnn_vgg19.py --workdir runs/rcnn_vgg19 --config.data.root=DATA \
      --config.train.init_from=runs/fcos_vgg19
"""

import fcos_vgg19
import rcnn_defaults


def get_config(preset: str = "front3d"):
    c = fcos_vgg19.get_config(preset)
    c.name = "rcnn_vgg19"
    c.rcnn = rcnn_defaults.rcnn_config()
    rcnn_defaults.stage2_optim(c)
    c.eval.best_metric = "ap_50"
    return c
