"""Every paper config builds its detector with the documented parameter count and passes the
training loss (a whole train step for the VGG19 variants) and a prediction at 160^3 abstractly
(jax.eval_shape: shapes and dtypes, nothing computed). A real paper-size step is timed in
experiments/bench_train.py."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from conftest import REPO
from nerfrpn_jax.train import optim
from nerfrpn_jax.train import step as step_lib
from nerfrpn_jax.train.config_utils import load_config
from nerfrpn_jax.train.model import build_trainable
from nerfrpn_jax.models.parameters import count_parameters
from nerfrpn_jax.train.state import create_train_state

# Backbone + FPN parameter counts documented in nerfrpn_jax/models/backbones.py (4 input
# channels), and the heads' at width 256 with 4 convs (anchor_head.py, fcos_head.py).
EXTRACTOR = {"vgg19": 60_266_560 + 7_440_384, "resnet50": 46_220_928 + 6_293_248,
             "swin_s": 50_458_422 + 7_448_576}
HEAD = {"anchor": 7_108_981, "fcos": 14_231_054}
SIZE = 160


def _abstract_batch(boxes: int = 4) -> dict:
    s = jax.ShapeDtypeStruct
    return {
        "grid": s((1, SIZE, SIZE, SIZE, 4), np.float32), "mask": s((1, SIZE, SIZE, SIZE), np.bool_),
        "boxes": s((1, boxes, 7), np.float32), "box_mask": s((1, boxes), np.bool_),
        "sizes": s((1, 3), np.int32), "index": s((1,), np.int32), "valid": s((1,), np.bool_),
    }


@pytest.mark.parametrize("head", ["anchor", "fcos"])
@pytest.mark.parametrize("backbone", ["vgg19", "resnet50", "swin_s"])
def test_paper_config_train_step_and_predict_shapes(head, backbone):
    config = load_config(str(REPO / "configs" / f"{head}_{backbone}.py"))
    model = build_trainable(config)
    tx = optim.make_optimizer(config.optim)
    schedule = optim.make_schedule(config.optim, 1000)
    batch = _abstract_batch()
    state = jax.eval_shape(lambda b: create_train_state(model, tx, b, 0), batch)
    assert count_parameters(state.params) == EXTRACTOR[backbone] + HEAD[head]
    if backbone == "vgg19":  # the whole train step (augmentation, gradients, guarded update)
        step = step_lib.make_train_step(model, tx, schedule, augment=step_lib.augment_kwargs(config.augment),
                                        axis_name=None)
        new_state, metrics = jax.eval_shape(step, state, batch)
        assert jax.tree.structure(new_state) == jax.tree.structure(state)
        for a, b in zip(jax.tree.leaves(new_state), jax.tree.leaves(state)):
            assert (a.shape, a.dtype) == (b.shape, b.dtype)
        assert metrics["loss"].shape == () and metrics["input_finite"].shape == (1,)
        parts = metrics["parts"]
    else:  # the training-mode loss only (tracing gradients of Swin-S / ResNet-50 costs ~3x more)
        loss, (parts, new_model_state) = jax.eval_shape(
            lambda s, b: model.loss(s.params, s.model_state, b, jax.random.PRNGKey(0), None), state, batch)
        assert loss.shape == ()
        assert jax.tree.structure(new_model_state) == jax.tree.structure(state.model_state)
    fcos_parts = {"cls", "box", "centerness", "offset"}
    assert set(parts) == ({"objectness", "box"} if head == "anchor" else fcos_parts)
    out = jax.eval_shape(lambda s, b: step_lib.make_predict_step(model)(s, b), state, batch)
    k = config.postprocess.post_nms_top_k
    assert out["boxes"].shape == (1, k, 7) and out["scores"].shape == (1, k) and out["valid"].shape == (1, k)
