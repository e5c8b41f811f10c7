"""NeRF-RPN, anchor-based head on a VGG19 (EF variant) backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/anchor_vgg19.py --workdir runs/anchor_vgg19 --config.data.root=DATA
  nerfrpn train --config configs/anchor_vgg19.py:hypersim ...  (front3d (default), hypersim, scannet)
"""

from nerfrpn_jax.train.presets import paper_config


def get_config(preset: str = "front3d"):
    return paper_config("anchor", "vgg19", preset)
