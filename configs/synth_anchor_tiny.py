r"""CPU-sized anchor-based RPN + VGG19 on the synthetic rooms (see configs/synth_fcos_tiny.py).

  nerfrpn train --config configs/synth_anchor_tiny.py --workdir runs/synth_anchor \
      --config.data.root=data/synth
"""

from nerfrpn_jax.train.presets import cpu_config


def get_config():
    return cpu_config("anchor", "vgg19")
