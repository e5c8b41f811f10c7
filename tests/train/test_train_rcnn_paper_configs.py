"""The two-stage paper configs build with the documented parameter count and pass a whole train
step (VGG19) or the training loss (Swin-S) and a prediction abstractly (jax.eval_shape) at a
reduced input size (64^3): 2,500 RoIs after NMS 0.3, 256 sampled, the frozen-RPN mask."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import REPO
from test_train_paper_configs import EXTRACTOR, HEAD

from nerfrpn_jax.models.parameters import count_parameters
from nerfrpn_jax.train import optim
from nerfrpn_jax.train import step as step_lib
from nerfrpn_jax.train.config_utils import load_config
from nerfrpn_jax.train.model import build_trainable, trainable_mask
from nerfrpn_jax.train.state import create_train_state

SIZE = 64
# 2 x (conv 3^3, 256 -> 256, with bias) + objectness (27 * 256 -> 2) + deltas (27 * 256 -> 7)
RCNN_HEAD = 2 * (27 * 256 * 256 + 256) + (27 * 256 * 2 + 2) + (27 * 256 * 7 + 7)


def _abstract_batch(boxes: int = 4) -> dict:
    s = jax.ShapeDtypeStruct
    return {
        "grid": s((1, SIZE, SIZE, SIZE, 4), np.float32), "mask": s((1, SIZE, SIZE, SIZE), np.bool_),
        "boxes": s((1, boxes, 7), np.float32), "box_mask": s((1, boxes), np.bool_),
        "sizes": s((1, 3), np.int32), "index": s((1,), np.int32), "valid": s((1,), np.bool_),
    }


@pytest.mark.parametrize("backbone", ["vgg19", "swin_s"])
def test_two_stage_paper_config_shapes(backbone):
    config = load_config(str(REPO / "configs" / f"rcnn_{backbone}.py"))
    assert (config.optim.lr, config.optim.weight_decay) == (1e-4, 1e-4)
    assert (config.rcnn.num_rois, config.rcnn.roi_nms_iou, config.rcnn.num_samples) == (2500, 0.3, 256)
    model = build_trainable(config)
    tx = optim.make_optimizer(config.optim)
    batch = _abstract_batch()
    state = jax.eval_shape(lambda b: create_train_state(model, tx, b, 0), batch)
    assert count_parameters(state.params) == EXTRACTOR[backbone] + HEAD["fcos"] + RCNN_HEAD
    mask = trainable_mask(config, state.params)
    assert not any(jax.tree.leaves(mask["features"])) and all(jax.tree.leaves(mask["rcnn"]))
    if backbone == "vgg19":
        step = step_lib.make_train_step(model, tx, optim.make_schedule(config.optim, 100),
                                        augment=step_lib.augment_kwargs(config.augment), axis_name=None,
                                        trainable=mask)
        new_state, metrics = jax.eval_shape(step, state, batch)
        for a, b in zip(jax.tree.leaves(new_state), jax.tree.leaves(state)):
            assert (a.shape, a.dtype) == (b.shape, b.dtype)
        parts = metrics["parts"]
    else:
        loss, (parts, _) = jax.eval_shape(
            lambda s, b: model.loss(s.params, s.model_state, b, jax.random.PRNGKey(0), None), state, batch)
        assert loss.shape == ()
    assert set(parts) == {"rcnn_objectness", "rcnn_box", "rcnn_category", "rcnn_foreground"}
    out = jax.eval_shape(lambda s, b: step_lib.make_predict_step(model)(s, b), state, batch)
    assert out["boxes"].shape == (1, 2500, 7) and out["scores"].shape == (1, 2500)
    assert "categories" not in out  # the paper's head: objectness and boxes only
