"""Second-stage losses (paper supplement: "similar to eq. 3" with the RoI-frame deltas g).

``L = L_obj + box_weight * L_box + category_weight * L_cat`` over the sampled RoIs of the whole
batch (`rcnn_targets.rcnn_targets`), the head run on ``targets["rois"]``:

* ``L_obj``: 2-way softmax cross entropy (class 1 = object), averaged over valid samples;
* ``L_box``: smooth L1 (``smooth_l1_beta``, 1/9 as the RPN's) on the 7 deltas, summed over the
  foreground samples and divided by the number of valid samples (the project's RPN / torchvision
  normalisation); ``box_weight`` = lambda = 5 (paper); beyond the paper, ``yaw_weight`` scales
  the yaw delta's term (1: the paper's plain sum; its target g_theta = d_theta / (2 pi) spans
  only [-1/8, 1/8), so a 20 deg turn weighs what a 5 % shift of the centre does);
* ``L_cat``: (K + 1)-way softmax cross entropy (class 0 = background) averaged over the
  samples with a category target (``category_valid``); 0 when there are none or the head has
  no category output.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nerfrpn_jax.models.losses import smooth_l1
from nerfrpn_jax.models.roi_coder import NUM_DELTAS

PAPER_BOX_WEIGHT = 5.0


def softmax_cross_entropy(logits, labels):
    """Elementwise CE of integer labels: (..., K), (...) -> (...)."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.take_along_axis(logp, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]


def rcnn_loss(outputs, targets, *, box_weight: float = PAPER_BOX_WEIGHT,
              category_weight: float = 1.0, smooth_l1_beta: float = 1.0 / 9.0, yaw_weight: float = 1.0):
    """The second-stage objective.

    Args:
      outputs: `rcnn_head.RCNNHead` outputs on the sampled RoIs: ``logits`` (B, S, 2),
        ``deltas`` (B, S, 7), optionally ``category_logits`` (B, S, K + 1).
      targets: `rcnn_targets.rcnn_targets` output ((B, S) arrays).

    Returns:
      (total, {"objectness", "box", "category", "num_foreground"}) scalars.
    """
    valid, fg = targets["valid"], targets["is_foreground"]
    num_valid = jnp.maximum(jnp.sum(valid), 1).astype(jnp.float32)
    ce = softmax_cross_entropy(outputs["logits"], fg.astype(jnp.int32))
    obj = jnp.sum(jnp.where(valid, ce, 0.0)) / num_valid
    weights = jnp.ones((NUM_DELTAS,), jnp.float32).at[NUM_DELTAS - 1].set(yaw_weight)
    per_roi = jnp.sum(weights * smooth_l1(outputs["deltas"] - targets["deltas"], smooth_l1_beta), axis=-1)
    box = jnp.sum(jnp.where(fg & valid, per_roi, 0.0)) / num_valid
    total = obj + box_weight * box
    cat = jnp.zeros((), jnp.float32)
    if "category_logits" in outputs:
        cat_valid = targets["category_valid"] & valid
        cat_ce = softmax_cross_entropy(outputs["category_logits"], targets["categories"])
        cat = jnp.sum(jnp.where(cat_valid, cat_ce, 0.0)) / jnp.maximum(jnp.sum(cat_valid), 1)
        total = total + category_weight * cat
    return total, {"objectness": obj, "box": box, "category": cat,
                   "num_foreground": jnp.sum(fg & valid)}
