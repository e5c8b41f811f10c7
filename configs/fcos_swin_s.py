"""NeRF-RPN, anchor-free (FCOS) head on a Swin-S backbone + FPN, with the paper's training defaults.

  nerfrpn train --config configs/fcos_swin_s.py --workdir runs/fcos_swin_s --config.data.root=DATA
  nerfrpn train --config configs/fcos_swin_s.py:hypersim ...  (front3d (default), hypersim, scannet)
"""

from nerfrpn_jax.train.presets import paper_config


def get_config(preset: str = "front3d"):
    return paper_config("fcos", "swin_s", preset)
