"""`two_stage.stage_outputs` with ``refine_steps``: each pass of the second-stage head runs on the
boxes the previous pass refined, checked against the passes written out by hand (tiny random
two-stage model); one pass is the paper's path, re-scoring never iterates, and ``refine_top_k``
gives the first pass's best RoIs all the passes and the others one."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models import roi_coder, two_stage
from nerfrpn_jax.models.detector import proposals_from_outputs
from nerfrpn_jax.testing import random_model, shrink_two_stage
from nerfrpn_jax.train.config_utils import load_config


@pytest.fixture(scope="module")
def tiny():
    config = Path(__file__).resolve().parents[2] / "configs" / "synth_rcnn_tiny.py"
    c = shrink_two_stage(load_config(str(config)))
    c.rcnn.refine_steps = 1  # the paper's one pass; the tests build the other counts from it
    model = random_model(c, seed=3)
    rng = np.random.default_rng(0)
    grid = rng.uniform(0.0, 1.0, (1, 32, 32, 32, 4)).astype(np.float32)
    mask = np.zeros((1, 32, 32, 32), bool)
    mask[:, :30, :28, :20] = True
    grid[~mask] = 0.0
    batch = {"grid": jnp.asarray(grid), "mask": jnp.asarray(mask), "sizes": jnp.asarray([[30.0, 28.0, 20.0]])}
    return model.detector, model.variables, batch


def _with_steps(detector, steps, top_k=None):
    return detector.clone(second=dataclasses.replace(detector.second, refine_steps=steps, refine_top_k=top_k))


def _passes_by_hand(detector, variables, batch, steps):
    features, outputs = detector.apply(variables, batch["grid"], False, method=two_stage.TwoStageDetector.forward)
    rois = proposals_from_outputs(detector.roi_source, outputs, batch["mask"], batch["sizes"])
    boxes, heads = rois["boxes"], []
    for _ in range(steps):
        pooled, grid_pooled = two_stage.pool_rois(detector, features, boxes, batch["sizes"], batch["grid"])
        heads.append(detector.apply(variables, pooled, boxes, grid_pooled,
                                    method=two_stage.TwoStageDetector.classify))
        boxes = jnp.where(rois["valid"][..., None], roi_coder.decode(heads[-1]["deltas"], boxes), boxes)
    return rois, heads


def test_three_passes_match_the_passes_by_hand(tiny):
    detector, variables, batch = tiny
    rois, heads = _passes_by_hand(detector, variables, batch, 3)
    assert bool(jnp.any(rois["valid"]))
    stage = two_stage.stage_outputs(_with_steps(detector, 3), variables, batch)
    second_rois = roi_coder.decode(heads[1]["deltas"], roi_coder.decode(heads[0]["deltas"], rois["boxes"]))
    valid = np.asarray(rois["valid"])
    np.testing.assert_allclose(np.asarray(stage["rois"])[valid], np.asarray(second_rois)[valid], rtol=1e-5,
                               atol=1e-4)
    np.testing.assert_allclose(stage["head"]["deltas"], heads[2]["deltas"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(stage["head"]["logits"], heads[2]["logits"], rtol=1e-4, atol=1e-5)
    # the passes move the boxes: a third pass is not the first
    assert float(jnp.max(jnp.abs(stage["rois"] - rois["boxes"])[valid])) > 1e-3
    # the final boxes are the third refinement of the RPN's RoIs
    dets = two_stage.detections(_with_steps(detector, 3), stage)
    third = np.asarray(roi_coder.decode(heads[2]["deltas"], stage["rois"]))[0]
    kept = np.asarray(dets["valid"])[0]
    np.testing.assert_allclose(np.asarray(dets["boxes"])[0][kept], third[np.asarray(dets["roi_indices"])[0][kept]],
                               rtol=1e-5, atol=1e-4)


def test_top_k_rois_get_every_pass_and_the_rest_one(tiny):
    detector, variables, batch = tiny
    rois, heads = _passes_by_hand(detector, variables, batch, 3)
    valid = np.asarray(rois["valid"])[0]
    assert valid.sum() > 8
    top_k = int(valid.sum()) // 2
    stage = two_stage.stage_outputs(_with_steps(detector, 3, top_k), variables, batch)
    first = np.where(valid, np.asarray(jax.nn.softmax(heads[0]["logits"], -1))[0, :, 1], -np.inf)
    top = np.zeros(len(valid), bool)
    top[np.argsort(-first, kind="stable")[:top_k]] = True
    full = two_stage.stage_outputs(_with_steps(detector, 3), variables, batch)
    for key in ("deltas", "logits", "category_logits"):
        got = np.asarray(stage["head"][key])[0]
        np.testing.assert_allclose(got[top], np.asarray(full["head"][key])[0][top], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(got[~top], np.asarray(heads[0][key])[0][~top], rtol=1e-4, atol=1e-5)
    got = np.asarray(stage["rois"])[0]
    np.testing.assert_allclose(got[top & valid], np.asarray(full["rois"])[0][top & valid], rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(got[~top], np.asarray(rois["boxes"])[0][~top])
    # a top k of every RoI is the full path
    every = two_stage.stage_outputs(_with_steps(detector, 3, len(valid)), variables, batch)
    np.testing.assert_array_equal(every["head"]["deltas"], full["head"]["deltas"])


def test_one_pass_is_the_default_path_and_rescoring_never_iterates(tiny):
    detector, variables, batch = tiny
    rois, heads = _passes_by_hand(detector, variables, batch, 1)
    one = two_stage.stage_outputs(detector, variables, batch)
    assert detector.second.refine_steps == 1
    np.testing.assert_array_equal(one["rois"], rois["boxes"])
    np.testing.assert_allclose(one["head"]["logits"], heads[0]["logits"], rtol=1e-5, atol=1e-6)
    args = (variables, batch["grid"], batch["mask"], batch["sizes"])
    rescored = two_stage.network_detections(_with_steps(detector, 3), *args, stage="rescore")[0]
    rescored_one = two_stage.network_detections(detector, *args, stage="rescore")[0]
    np.testing.assert_array_equal(rescored["boxes"], rescored_one["boxes"])
    refined = two_stage.network_detections(_with_steps(detector, 3), *args, stage="refine")[0]
    refined_one = two_stage.network_detections(detector, *args, stage="refine")[0]
    assert not np.allclose(refined["boxes"], refined_one["boxes"])


def test_bad_refine_steps_are_named(tiny):
    detector, variables, batch = tiny
    with pytest.raises(ValueError, match="refine_steps must be >= 1, found 0"):
        two_stage.stage_outputs(detector, variables, batch, refine_steps=0)
    with pytest.raises(ValueError, match=r"need refine_steps >= 1, found 0"):
        two_stage.SecondStageConfig(refine_steps=0)
