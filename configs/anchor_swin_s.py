"""NeRF-RPN, anchor-based head on a Swin-S backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/anchor_swin_s.py --workdir runs/anchor_swin_s --config.data.root=DATA
  nerfrpn train --config configs/anchor_swin_s.py:hypersim ...  (front3d (default), hypersim, scannet)

The hyperparameters shared by all six paper variants are in configs/paper_defaults.py.
"""

import ml_collections
import paper_defaults


def get_config(preset: str = "front3d"):
    c = paper_defaults.base_config(preset)
    c.name = "anchor_swin_s"
    c.model.head = "anchor"
    c.model.backbone = "swin_s"
    c.model.backbone_kwargs = ml_collections.ConfigDict(dict(width_mult=1.0, depth_mult=1.0,
                                                             drop_path_rate=0.1))  # stochastic depth
    return c
