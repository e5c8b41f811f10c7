r"""CPU-sized anchor-based RPN + VGG19 on the synthetic rooms (see configs/synth_fcos_tiny.py).

  nerfrpn train --config configs/synth_anchor_tiny.py --workdir runs/synth_anchor \
      --config.data.root=data/synth
"""

import ml_collections
import paper_defaults


def get_config():
    c = paper_defaults.base_config("synth")
    c.name = "synth_anchor_vgg19_tiny"
    c.model.head = "anchor"
    c.model.backbone = "vgg19"
    # width x1/8 and half depth; the stride-2 stem of the paper's VGG19
    c.model.backbone_kwargs = ml_collections.ConfigDict(dict(width_mult=0.125, depth_mult=0.5, stem=True))
    c.model.fpn_channels = 32
    c.model.head_convs = 2
    c.data.cache_scenes = 256
    c.train.batch_size = 2
    c.train.num_epochs = 0
    c.train.num_steps = 200
    c.train.log_every_steps = 10
    c.train.checkpoint_every_steps = 50
    c.eval.every_epochs = 5
    c.eval.top_ks = (50, 100, 300)
    c.postprocess.pre_nms_top_k = 300
    c.postprocess.post_nms_top_k = 300
    c.anchor.num_samples = 64
    return c
