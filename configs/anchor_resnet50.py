"""NeRF-RPN, anchor-based head on a ResNet-50 backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/anchor_resnet50.py --workdir runs/anchor_resnet50 --config.data.root=DATA
  nerfrpn train --config configs/anchor_resnet50.py:hypersim ...  (front3d (default), hypersim, scannet)

The hyperparameters shared by all six paper variants are in configs/paper_defaults.py.
"""

import ml_collections
import paper_defaults


def get_config(preset: str = "front3d"):
    c = paper_defaults.base_config(preset)
    c.name = "anchor_resnet50"
    c.model.head = "anchor"
    c.model.backbone = "resnet50"
    c.model.backbone_kwargs = ml_collections.ConfigDict(dict(width_mult=1.0, depth_mult=1.0))
    return c
