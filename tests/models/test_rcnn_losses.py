"""Second-stage losses on hand-worked examples, masks, the lambda weight and finite gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def test_periodic_yaw_loss_hand_worked_and_quarter_turn_free():
    t = _targets()
    logits = np.zeros((1, 4, 2), np.float32)
    deltas = np.zeros((1, 4, 7), np.float32)
    deltas[0, 0, 0] = 1.0
    deltas[0, 1, 2] = 0.5  # a z residual: 0.5 - 1/18, as with smooth L1
    z = 0.5 - 1 / 18
    for turn_deg, expected in ((20.0, (1 - math.cos(math.radians(80.0))) / 16), (90.0, 0.0), (45.0, 2 / 16),
                               (-90.0, 0.0)):
        d = deltas.copy()
        d[0, 0, 6] = math.radians(turn_deg) / (2 * math.pi)  # g_theta of that yaw difference
        for w in (1.0, 4.0):
            _, parts = rl.rcnn_loss({"logits": logits, "deltas": d}, t, yaw_weight=w, yaw_loss="periodic")
            np.testing.assert_allclose(parts["box"], (w * expected + z) / 3, rtol=1e-5, atol=1e-7)


def test_periodic_yaw_loss_gradient_matches_finite_differences():
    t = _targets()
    logits = np.zeros((1, 4, 2), np.float32)

    def box(g):
        d = jnp.zeros((1, 4, 7), jnp.float32).at[0, 0, 0].set(1.0).at[0, 0, 6].set(g)
        return rl.rcnn_loss({"logits": logits, "deltas": d}, t, yaw_weight=4.0, yaw_loss="periodic")[1]["box"]

    for g in (0.01, 0.07, 0.11, -0.2):
        eps = 1e-3
        numeric = (box(g + eps) - box(g - eps)) / (2 * eps)
        np.testing.assert_allclose(jax.grad(box)(g), numeric, rtol=2e-3, atol=1e-4)
        # d/dg of 4 (1 - cos(8 pi g)) / 16 over 3 valid samples
        np.testing.assert_allclose(jax.grad(box)(g), 4 * 8 * math.pi * math.sin(8 * math.pi * g) / 16 / 3,
                                   rtol=1e-4, atol=1e-6)


def test_unknown_yaw_loss_is_named():
    t = _targets()
    outputs = {"logits": np.zeros((1, 4, 2), np.float32), "deltas": np.zeros((1, 4, 7), np.float32)}
    with pytest.raises(ValueError, match="yaw_loss must be one of .*found 'cosine'"):
        rl.rcnn_loss(outputs, t, yaw_loss="cosine")
