"""Second-stage head: output shapes, parameter counts, initial outputs, score helpers, and the
stage-2 post-processing (threshold, NMS, refine vs re-score, categories) on hand-built outputs."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models import rcnn_head as rh
from nerfrpn_jax.models import rcnn_losses as rl
from nerfrpn_jax.models import rcnn_postprocess as rp
from nerfrpn_jax.models import roi_align, roi_coder


def _count(params):
    return sum(int(np.prod(p.shape)) for p in jax.tree.leaves(params))


def _random_params(shapes, seed=0):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: jnp.asarray(rng.normal(0, 0.1, s.shape), jnp.float32), shapes)


def test_shapes_and_parameter_counts():
    x = jnp.ones((2, 5, 3, 3, 3, 4))
    head = rh.RCNNHead(num_categories=3)
    params = jax.jit(head.init)(jax.random.PRNGKey(0), x)
    out = jax.jit(head.apply)(params, x)
    assert {k: v.shape for k, v in out.items()} == {
        "logits": (2, 5, 2), "deltas": (2, 5, 7), "category_logits": (2, 5, 4)}
    # flatten 108 -> 2, 7 and 4 outputs with biases.
    assert _count(params) == 109 * 2 + 109 * 7 + 109 * 4
    # A fresh head: deltas ~ 0 (N(0, 0.001) kernel), objectness near 50/50.
    assert float(jnp.max(jnp.abs(out["deltas"]))) < 0.05
    head = rh.RCNNHead(num_convs=2, conv_width=8)
    # Shapes only (the conv initialisers are slow to compile on the CPU); random values.
    params = _random_params(jax.eval_shape(head.init, jax.random.PRNGKey(0), x))
    out = jax.jit(head.apply)(params, x)
    assert set(out) == {"logits", "deltas"}
    convs = (27 * 4 * 8 + 8) + (27 * 8 * 8 + 8)
    assert _count(params) == convs + 217 * 2 + 217 * 7
    with pytest.raises(ValueError, match=r"\(\.\.\., S, S, S, C\)"):
        rh.RCNNHead().init(jax.random.PRNGKey(0), jnp.ones((5, 3, 2, 3, 4)))


def test_score_helpers():
    logits = np.array([[0.0, math.log(3.0)], [2.0, 2.0]], np.float32)
    np.testing.assert_allclose(rh.objectness_scores(logits), [0.75, 0.5], rtol=1e-6)
    cat = np.array([[5.0, 0.0, math.log(2.0)], [0.0, 1.0, 1.0]], np.float32)
    labels, probs = rh.category_predictions(cat)
    np.testing.assert_array_equal(labels, [2, 1])  # background excluded, ties: lowest index
    p = np.exp(cat) / np.exp(cat).sum(-1, keepdims=True)
    np.testing.assert_allclose(probs, [p[0, 2], p[1, 1]], rtol=1e-6)


def _logits(p):
    return [0.0, math.log(p / (1 - p))]


def test_postprocess_threshold_nms_refine_and_categories():
    rois = np.array([[[10.0, 10.0, 5.0, 4.0, 4.0, 4.0, 0.0],  # a 0.9
                      [10.5, 10.0, 5.0, 4.0, 4.0, 4.0, 0.0],  # b 0.8 overlaps a: suppressed
                      [30.0, 10.0, 5.0, 4.0, 4.0, 4.0, 0.3],  # c 0.4: below 0.5
                      [50.0, 10.0, 5.0, 4.0, 4.0, 4.0, 0.0],  # d 0.95 but invalid
                      [20.0, 30.0, 5.0, 6.0, 2.0, 4.0, 0.5]]], np.float32)  # e 0.6
    valid = np.array([[True, True, True, False, True]])
    logits = np.array([[_logits(p) for p in (0.9, 0.8, 0.4, 0.95, 0.6)]], np.float32)
    deltas = np.zeros((1, 5, 7), np.float32)
    deltas[0, 4] = [0.5, 0.0, 0.0, math.log(2.0), 0.0, 0.0, 0.01]
    cat = np.zeros((1, 5, 4), np.float32)
    cat[0, 0, 3] = 2.0
    cat[0, 4, 1] = 1.0
    cat[0, 4, 0] = 5.0  # background most likely, still labelled with the best object class
    outputs = {"logits": logits, "deltas": deltas, "category_logits": cat}
    out = jax.jit(lambda r, v, o: rp.rcnn_detections(r, v, o, max_output=4))(rois, valid, outputs)
    out = jax.tree.map(lambda a: np.asarray(a[0]), out)
    np.testing.assert_array_equal(out["valid"], [1, 1, 0, 0])
    np.testing.assert_array_equal(out["roi_indices"][:2], [0, 4])
    np.testing.assert_allclose(out["scores"], [0.9, 0.6, 0, 0], rtol=1e-5)
    np.testing.assert_allclose(out["boxes"][0], rois[0, 0], atol=1e-5)
    np.testing.assert_allclose(out["boxes"][1], roi_coder.decode(deltas[0, 4], rois[0, 4]),
                               atol=1e-5)
    assert out["boxes"][1, 3] == pytest.approx(12.0)
    np.testing.assert_array_equal(out["categories"], [3, 1, 0, 0])
    assert np.all(out["boxes"][2:] == 0)
    # Re-scoring only: the RoIs themselves; lower threshold keeps c too; no categories.
    out = rp.rcnn_detections(rois, valid, {"logits": logits, "deltas": deltas}, refine=False,
                             score_threshold=0.3)
    out = jax.tree.map(lambda a: np.asarray(a[0]), out)
    assert "categories" not in out and out["boxes"].shape == (5, 7)
    np.testing.assert_array_equal(out["roi_indices"][:3], [0, 4, 2])
    np.testing.assert_allclose(out["boxes"][:3], rois[0, [0, 4, 2]], atol=1e-6)
    np.testing.assert_array_equal(out["valid"], [1, 1, 1, 0, 0])


def test_features_to_loss_gradients():
    """Pyramid features -> rotated RoI align -> head (2 convs, categories) -> loss, jitted: the
    gradient reaches the features (and only the cells the RoIs read) and every parameter."""
    rng = np.random.default_rng(0)
    feats = [jnp.asarray(rng.normal(size=(8, 6, 4, 4)), jnp.float32),
             jnp.asarray(rng.normal(size=(4, 3, 2, 4)), jnp.float32)]
    rois = jnp.asarray([[6.0, 6.0, 4.0, 4.0, 3.0, 3.0, 0.4], [20.0, 14.0, 8.0, 16.0, 12.0, 8.0, -1.0],
                        [26.0, 20.0, 12.0, 3.0, 3.0, 3.0, 0.0], [9.0, 7.0, 5.0, 5.0, 5.0, 5.0, 2.0]])
    head = rh.RCNNHead(num_convs=2, num_categories=3)
    params = _random_params(jax.eval_shape(head.init, jax.random.PRNGKey(0), jnp.ones((4, 3, 3, 3, 4))))
    targets = {"valid": jnp.array([[True, True, True, False]]),
               "is_foreground": jnp.array([[True, False, True, False]]),
               "deltas": jnp.asarray(rng.normal(0, 0.1, (1, 4, 7)), jnp.float32),
               "categories": jnp.array([[2, 0, 3, 0]]),
               "category_valid": jnp.array([[True, True, True, False]])}

    def loss(params, feats):
        pooled = roi_align.multilevel_roi_align(feats, rois, (4, 8), canonical_scale=8.0,
                                                canonical_level=3)
        out = jax.tree.map(lambda a: a[None], head.apply(params, pooled))
        return rl.rcnn_loss(out, targets)[0]

    g_params, g_feats = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, feats)
    for g in jax.tree.leaves((g_params, g_feats)):
        assert np.all(np.isfinite(np.asarray(g)))
    assert all(float(jnp.max(jnp.abs(g))) > 0 for g in jax.tree.leaves(g_params))
    assert float(jnp.max(jnp.abs(g_feats[0]))) > 0 and float(jnp.max(jnp.abs(g_feats[1]))) > 0
    # Fine level: RoI 0 reads x cells 0-2, RoI 2 cells 5-7, RoI 3 is not a valid sample (no
    # gradient): x cells 3 and 4 get none.
    assert float(jnp.max(jnp.abs(g_feats[0][3:5]))) == 0.0
    assert float(jnp.max(jnp.abs(g_feats[0][5:]))) > 0.0


def test_roi_geometry_features_and_head_options():
    rois = np.array([[1.0, 2.0, 3.0, 2.0, 8.0, 4.0, 0.3],  # w < l
                     [9.0, 9.0, 9.0, 8.0, 2.0, 4.0, -1.2],  # the same size, w / l swapped, elsewhere
                     [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)  # a padded row
    g = np.asarray(rh.roi_geometry_features(rois))
    np.testing.assert_allclose(g[0], np.log([8.0, 2.0, 4.0]), rtol=1e-6)
    np.testing.assert_array_equal(g[0], g[1])
    np.testing.assert_allclose(g[2], np.log([0.5, 0.5, 0.5]), rtol=1e-6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        rh.roi_geometry_features(np.ones((2, 6)))

    x = jnp.ones((2, 5, 3, 3, 3, 4))
    boxes = jnp.broadcast_to(jnp.asarray(rois[0]), (2, 5, 7))
    head = rh.RCNNHead(num_categories=3, roi_geometry=True)
    params = head.init(jax.random.PRNGKey(0), x, boxes)
    # flatten 108 + 3 sizes -> 2, 7 and 4 outputs, with biases.
    assert _count(params) == 112 * (2 + 7 + 4)
    out = head.apply(params, x, boxes)
    assert out["category_logits"].shape == (2, 5, 4)
    bigger = boxes.at[..., 3:6].multiply(2.0)
    moved = boxes.at[..., :3].add(5.0).at[..., 6].add(1.0)
    assert not np.allclose(head.apply(params, x, bigger)["category_logits"], out["category_logits"])
    np.testing.assert_allclose(head.apply(params, x, moved)["category_logits"], out["category_logits"],
                               rtol=1e-6)  # size only: position and yaw do not enter
    with pytest.raises(ValueError, match=r"expected rois \(2, 5, 7\)"):
        head.apply(params, x)


def test_grid_branch_starts_at_zero_and_checks_its_input():
    """The input-grid branch adds zero-initialised outputs: a fresh head with it predicts what
    the same head without it does, its gradients reach the branch's output layers, and a missing
    or misshapen ``grid_pooled`` is named."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 5, 3, 3, 3, 4)), jnp.float32)
    g = jnp.asarray(np.random.default_rng(1).uniform(size=(2, 5, 6, 6, 6, 2)), jnp.float32)
    plain = rh.RCNNHead(num_categories=3)
    with_grid = rh.RCNNHead(num_categories=3, grid_width=4)
    p_plain = plain.init(jax.random.PRNGKey(0), x)
    p_grid = with_grid.init(jax.random.PRNGKey(0), x, None, g)
    assert set(p_grid["params"]) == set(p_plain["params"]) | {
        "grid_conv_0", "grid_conv_1", "grid_embed", "grid_objectness", "grid_deltas", "grid_category"}
    shared = {"params": {**p_grid["params"], **p_plain["params"]}}
    a, b = plain.apply(p_plain, x), with_grid.apply(shared, x, None, g)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-6)
    grads = jax.grad(lambda p: jnp.sum(with_grid.apply({"params": p}, x, None, g)["deltas"][..., 6]))(
        shared["params"])
    assert float(jnp.abs(grads["grid_deltas"]["kernel"]).max()) > 0
    with pytest.raises(ValueError, match=r"grid_width=4.*expected grid_pooled"):
        with_grid.apply(shared, x)
    with pytest.raises(ValueError, match=r"grid_width=4.*found \(2, 5, 6, 6, 5, 2\)"):
        with_grid.apply(shared, x, None, g[..., :5, :])
    with pytest.raises(ValueError, match=r"grid_width=0.*no grid_pooled"):
        plain.apply(p_plain, x, None, g)
