"""NeRF-RPN, anchor-free (FCOS) head on a VGG19 (EF) backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/fcos_vgg19.py --workdir runs/fcos_vgg19 --config.data.root=DATA
  nerfrpn train --config configs/fcos_vgg19.py:hypersim ...  (front3d (default), hypersim, scannet)
"""

from nerfrpn_jax.train.presets import paper_config


def get_config(preset: str = "front3d"):
    return paper_config("fcos", "vgg19", preset)
