"""NeRF-RPN, anchor-free (FCOS) head on a VGG19 (EF) backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/fcos_vgg19.py --workdir runs/fcos_vgg19 --config.data.root=DATA
  nerfrpn train --config configs/fcos_vgg19.py:hypersim ...  (front3d (default), hypersim, scannet)

The hyperparameters shared by all six paper variants are in configs/paper_defaults.py.
"""

import ml_collections
import paper_defaults


def get_config(preset: str = "front3d"):
    c = paper_defaults.base_config(preset)
    c.name = "fcos_vgg19"
    c.model.head = "fcos"
    c.model.backbone = "vgg19"
    # stride-2 stem: strides 4/8/16/32 (the reference drops it below 160^3, we never do silently)
    c.model.backbone_kwargs = ml_collections.ConfigDict(dict(width_mult=1.0, depth_mult=1.0, stem=True))
    return c
