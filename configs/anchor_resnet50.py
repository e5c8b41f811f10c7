"""NeRF-RPN, anchor-based head on a ResNet-50 backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/anchor_resnet50.py --workdir runs/anchor_resnet50 --config.data.root=DATA
  nerfrpn train --config configs/anchor_resnet50.py:hypersim ...  (front3d (default), hypersim, scannet)
"""

from nerfrpn_jax.train.presets import paper_config


def get_config(preset: str = "front3d"):
    return paper_config("anchor", "resnet50", preset)
