"""NeRF-RPN, anchor-free (FCOS) head on a ResNet-50 backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/fcos_resnet50.py --workdir runs/fcos_resnet50 --config.data.root=DATA
  nerfrpn train --config configs/fcos_resnet50.py:hypersim ...  (front3d (default), hypersim, scannet)

The hyperparameters shared by all six paper variants are in configs/paper_defaults.py.
"""

import ml_collections
import paper_defaults


def get_config(preset: str = "front3d"):
    c = paper_defaults.base_config(preset)
    c.name = "fcos_resnet50"
    c.model.head = "fcos"
    c.model.backbone = "resnet50"
    c.model.backbone_kwargs = ml_collections.ConfigDict(dict(width_mult=1.0, depth_mult=1.0))
    return c
