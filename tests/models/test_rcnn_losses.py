"""Second-stage losses on hand-worked examples, masks, the lambda weight and finite gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.models import rcnn_losses as rl


def _targets():
    """One scene, 4 slots: fg, fg, bg, unused."""
    deltas = np.zeros((1, 4, 7), np.float32)
    deltas[0, 0, 0] = 1.0
    return {
        "valid": np.array([[True, True, True, False]]),
        "is_foreground": np.array([[True, True, False, False]]),
        "deltas": deltas,
        "categories": np.array([[2, 1, 0, 0]], np.int32),
        "category_valid": np.array([[True, False, True, False]]),
    }


def test_softmax_cross_entropy_values():
    np.testing.assert_allclose(rl.softmax_cross_entropy(np.zeros((3, 2)), np.array([0, 1, 1])),
                               [math.log(2)] * 3, rtol=1e-6)
    got = rl.softmax_cross_entropy(np.array([[1.0, 2.0, 3.0]]), np.array([0]))
    np.testing.assert_allclose(got, [-math.log(math.e / (math.e + math.e**2 + math.e**3))], rtol=1e-6)


def test_hand_worked_loss():
    t = _targets()
    logits = np.zeros((1, 4, 2), np.float32)
    logits[0, 0] = [0.0, math.log(3.0)]  # p(object) = 3/4
    logits[0, 3] = [100.0, -100.0]  # unused slot: ignored
    deltas = np.zeros((1, 4, 7), np.float32)
    deltas[0, 0, 0] = 0.5  # |diff| = 0.5 > 1/9: 0.5 - 1/18
    deltas[0, 1, 1] = 0.05  # |diff| = 0.05 < 1/9: 0.5 * 0.05^2 * 9
    deltas[0, 2, :] = 7.0  # background: ignored
    cat = np.zeros((1, 4, 3), np.float32)
    cat[0, 0] = [0.0, 0.0, math.log(2.0)]  # p(class 2) = 1/2
    cat[0, 1] = [9.0, 0.0, 0.0]  # no category target
    outputs = {"logits": logits, "deltas": deltas, "category_logits": cat}
    total, parts = rl.rcnn_loss(outputs, t)
    obj = (-math.log(0.75) + math.log(2) + math.log(2)) / 3
    box = ((0.5 - 1 / 18) + 0.5 * 0.05**2 * 9) / 3
    category = (math.log(2) + math.log(3)) / 2  # slot 2: uniform over 3, target background
    np.testing.assert_allclose(parts["objectness"], obj, rtol=1e-5)
    np.testing.assert_allclose(parts["box"], box, rtol=1e-5)
    np.testing.assert_allclose(parts["category"], category, rtol=1e-5)
    assert int(parts["num_foreground"]) == 2
    np.testing.assert_allclose(total, obj + 5.0 * box + category, rtol=1e-5)
    total, _ = rl.rcnn_loss(outputs, t, box_weight=1.0, category_weight=0.5)
    np.testing.assert_allclose(total, obj + box + 0.5 * category, rtol=1e-5)
    # Without a category output the term is 0 and absent from the total.
    total, parts = rl.rcnn_loss({"logits": logits, "deltas": deltas}, t)
    assert float(parts["category"]) == 0.0
    np.testing.assert_allclose(total, obj + 5.0 * box, rtol=1e-5)


def test_empty_sample_and_gradients_are_finite():
    t = jax.tree.map(np.zeros_like, _targets())
    rng = np.random.default_rng(0)
    outputs = {"logits": rng.normal(size=(1, 4, 2)), "deltas": rng.normal(size=(1, 4, 7)),
               "category_logits": rng.normal(size=(1, 4, 5))}
    outputs = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), outputs)
    total, _ = rl.rcnn_loss(outputs, t)
    assert float(total) == 0.0
    grads = jax.grad(lambda o: rl.rcnn_loss(o, _targets())[0])(outputs)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
    # Only the foreground rows get box gradients, only valid rows objectness gradients.
    assert np.all(np.asarray(grads["deltas"])[0, 2:] == 0)
    assert np.all(np.asarray(grads["logits"])[0, 3] == 0)


def test_yaw_weight_scales_the_yaw_delta_term_only():
    t = _targets()
    logits = np.zeros((1, 4, 2), np.float32)
    deltas = np.zeros((1, 4, 7), np.float32)
    deltas[0, 0, 0] = 1.0  # slot 0's x target exactly: no x term
    deltas[0, 0, 6] = 0.05  # a yaw residual of 0.05 (18 deg): 0.5 * 0.05^2 * 9
    deltas[0, 1, 2] = 0.5  # a z residual: 0.5 - 1/18
    outputs = {"logits": logits, "deltas": deltas}
    yaw, z = 0.5 * 0.05**2 * 9, 0.5 - 1 / 18
    for w in (1.0, 4.0, 0.0):
        _, parts = rl.rcnn_loss(outputs, t, yaw_weight=w)
        np.testing.assert_allclose(parts["box"], (w * yaw + z) / 3, rtol=1e-5)
    grads = jax.grad(lambda d: rl.rcnn_loss({"logits": logits, "deltas": d}, t, yaw_weight=4.0)[1]["box"])(
        jnp.asarray(deltas))
    np.testing.assert_allclose(grads[0, 0, 6], 4.0 * 0.05 * 9 / 3, rtol=1e-5)
