r"""CPU-sized FCOS + VGG19 on the synthetic rooms (the benchmark config of experiments/bench_train.py).

  nerfrpn data synth --out data/synth --num-scenes 40 --seed 0 --max-res 64
  nerfrpn train --config configs/synth_fcos_tiny.py --workdir runs/synth --config.data.root=data/synth \
      --config.train.num_steps=200

Width x1/8 and half depth in the backbone, a 32-channel FPN, a 2-conv head, global batch 2,
200 steps, top-300 proposals; the architecture's form, the schedule's shape, the losses and the
augmentation are the paper's.
"""

from nerfrpn_jax.train.presets import cpu_config


def get_config():
    return cpu_config("fcos", "vgg19")
