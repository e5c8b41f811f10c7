"""The detector wrapper: building from configs, a tiny forward + loss + gradient, prediction."""

import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from nerfrpn_jax.models import detector as dt

# A CPU-sized network: VGG19 at 1/16 width and 1 conv per stage, 16-channel FPN and head.
# Flax init under jit compiles ~6x faster with the "rbg" PRNG than with threefry.
KEY = jax.random.key(0, impl="rbg")
TINY = dict(backbone="vgg19", backbone_kwargs={"width_mult": 1 / 16, "depth_mult": 0.25},
            width=16, head_convs=1, lowering="lax", pre_nms_top_k=64, post_nms_top_k=32)


def _batch():
    rng = np.random.default_rng(0)
    grid = rng.uniform(size=(1, 64, 64, 32, 4)).astype(np.float32)
    mask = np.zeros((1, 64, 64, 32), bool)
    mask[:, :60, :50, :30] = True  # the scene is 60 x 50 x 30 voxels, padded to 64 x 64 x 32
    grid[~mask] = 0.0
    boxes = np.array([[[20, 20, 10, 16, 10, 8, 0.3], [40, 30, 15, 30, 20, 12, 0.0], [0] * 7]], np.float32)
    return {"grid": grid, "mask": mask, "boxes": boxes, "box_mask": np.array([[True, True, False]]),
            "sizes": np.array([[60, 50, 30]], np.int32)}


def test_build_from_config_dict_and_errors():
    cfg = ml_collections.ConfigDict(dict(TINY, head="anchor", nms_iou=0.3))
    det = dt.build_detector(cfg, num_samples=128)
    assert det.config.head == "anchor" and det.config.nms_iou == 0.3 and det.config.num_samples == 128
    assert det.config.backbone_kwargs == (("depth_mult", 0.25), ("width_mult", 1 / 16))
    assert det.strides == (4, 8, 16, 32)
    assert dt.build_detector(det.config).config == det.config
    assert dt.build_detector().config == dt.DetectorConfig()
    with pytest.raises(ValueError, match="unknown option"):
        dt.build_detector(anchors_per_cell=9)
    with pytest.raises(ValueError, match="head must be one of"):
        dt.build_detector(head="yolo")
    with pytest.raises(ValueError, match="fcos_reg_loss must be one of"):
        dt.build_detector(fcos_reg_loss="smooth_l1")


def test_tiny_anchor_detector_forward_loss_grad_predict():
    det = dt.build_detector(TINY, head="anchor")
    batch = _batch()
    outputs, variables = jax.jit(functools.partial(det.init_with_output, train=False))(
        KEY, batch["grid"])
    assert [o["logits"].shape for o in outputs] == [(1, 16, 16, 8, 13), (1, 8, 8, 4, 13),
                                                  (1, 4, 4, 2, 13), (1, 2, 2, 1, 13)]
    params = variables["params"]
    state = {k: v for k, v in variables.items() if k != "params"}
    assert "batch_stats" in state
    vg = jax.jit(jax.value_and_grad(functools.partial(dt.loss_fn, det), has_aux=True))
    (loss, (metrics, new_state)), grads = vg(params, state, batch, jax.random.key(1))
    assert np.isfinite(float(loss)) and set(metrics) == {"loss", "objectness", "box"}
    assert float(metrics["objectness"]) == pytest.approx(np.log(2), rel=0.05)  # logits ~0 at init
    leaves = jax.tree.leaves(grads)
    assert all(bool(jnp.isfinite(g).all()) for g in leaves)
    assert float(jnp.abs(grads["head"]["tower_0"]["kernel"]).max()) > 0
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    proposals = jax.jit(functools.partial(dt.predict, det))(variables, batch)
    boxes, valid = np.asarray(proposals["boxes"]), np.asarray(proposals["valid"])
    assert boxes.shape == (1, 32, 7) and valid.sum() > 0
    centres = boxes[valid][:, :3]
    assert np.all(centres >= 0) and np.all(centres <= [60, 50, 30])


def test_tiny_fcos_detector_forward_and_predict():
    det = dt.build_detector(TINY, head="fcos", fcos_num_scales=5)
    batch = _batch()
    variables = jax.jit(functools.partial(det.init, train=False))(KEY, batch["grid"])
    assert variables["params"]["head"]["scales"].shape == (5,)
    proposals = jax.jit(functools.partial(dt.predict, det))(variables, batch)
    scores, valid = np.asarray(proposals["scores"]), np.asarray(proposals["valid"])
    assert scores.shape == (1, 32) and valid.sum() > 0
    assert np.all(np.diff(scores[0][valid[0]]) <= 0)
    # Prior 0.01 and centerness 0.5 at init: scores near sqrt(0.005).
    assert np.all(np.abs(scores[0][valid[0]] - np.sqrt(0.005)) < 0.02)
