import jax
import numpy as np
import pytest

from nerfrpn_jax.boxes import nearest_parameterisation, rotated_iou_3d
from nerfrpn_jax.boxes.fusion import fuse_boxes_3d
from tests.boxes import oracles
from tests.boxes.test_nms import _clustered, _iou64


def _aligned64(box, ref_theta):
    """The form of ``box`` with the yaw nearest ``ref_theta``, by trying every quarter turn."""
    forms = []
    for k in range(-8, 9):
        swap = k % 2 == 1
        w, l = (box[4], box[3]) if swap else (box[3], box[4])
        forms.append(np.array([*box[:3], w, l, box[5], box[6] + k * np.pi / 2]))
    return min(forms, key=lambda f: abs(f[6] - ref_theta))


def _fuse64(boxes, scores, iou, threshold, num_views):
    """Float64 greedy clustering and weighted fusion: (fused boxes, scores, keepers, counts)."""
    order = np.argsort(-scores.astype(np.float64), kind="stable")
    taken = np.zeros(len(boxes), bool)
    out = []
    for i in order:
        if taken[i]:
            continue
        members = np.flatnonzero(~taken & (iou[i] > threshold))
        members = np.union1d(members, [i])
        taken[members] = True
        aligned = np.array([_aligned64(boxes[j].astype(np.float64), float(boxes[i, 6])) for j in members])
        w = scores[members].astype(np.float64)
        fused = (aligned * w[:, None]).sum(0) / w.sum()
        score = w.mean() * min(len(members), num_views) / num_views
        out.append((fused, score, int(i), len(members)))
    out.sort(key=lambda t: -t[1])
    return out


@pytest.mark.parametrize("threshold", [0.2, 0.5])
def test_clusters_and_fused_boxes_match_float64_loop(threshold):
    rng = np.random.default_rng(3)
    boxes = _clustered(rng, 80).astype(np.float32)
    scores = rng.uniform(0.05, 1.0, 80).astype(np.float32)
    expected = _fuse64(boxes, scores, _iou64(boxes.astype(np.float64)), threshold, num_views=4)
    got = jax.device_get(fuse_boxes_3d(boxes, scores, threshold, 80, num_views=4))
    n = len(expected)
    assert int(got["valid"].sum()) == n and not got["valid"][n:].any()
    assert sum(c for *_, c in expected) == 80  # every box in exactly one cluster
    np.testing.assert_array_equal(got["counts"][:n], [c for *_, c in expected])
    np.testing.assert_array_equal(got["indices"][:n], [k for _, _, k, _ in expected])
    np.testing.assert_allclose(got["scores"][:n], [s for _, s, _, _ in expected], rtol=1e-5)
    fused64 = np.array([f for f, *_ in expected])
    np.testing.assert_allclose(got["boxes"][:n, :6], fused64[:, :6], atol=2e-4)
    # Same yaw modulo pi (the output is wrapped to [-pi/2, pi/2)).
    dtheta = (got["boxes"][:n, 6] - fused64[:, 6] + np.pi / 2) % np.pi - np.pi / 2
    np.testing.assert_allclose(dtheta, 0.0, atol=1e-4)


def test_agreeing_views_keep_their_score_and_a_lone_box_loses_it():
    agreed = np.array([[10.0, 10.0, 5.0, 4.0, 2.0, 3.0, 0.3]] * 4, np.float32)
    agreed[:, 0] += np.array([-0.2, -0.1, 0.1, 0.2], np.float32)
    lone = np.array([[30.0, 30.0, 5.0, 3.0, 3.0, 3.0, 0.0]], np.float32)
    boxes = np.concatenate([agreed, lone])
    scores = np.array([0.8, 0.8, 0.8, 0.8, 0.9], np.float32)
    got = jax.device_get(fuse_boxes_3d(boxes, scores, 0.3, 5, num_views=4))
    assert got["valid"].tolist() == [True, True, False, False, False]
    np.testing.assert_allclose(got["scores"][:2], [0.8, 0.9 / 4], rtol=1e-6)
    np.testing.assert_allclose(got["boxes"][0], [10.0, 10.0, 5.0, 4.0, 2.0, 3.0, 0.3], atol=1e-5)
    assert got["counts"][:2].tolist() == [4, 1] and got["indices"][1] == 4


def test_yaw_is_averaged_across_the_w_l_swap():
    # The same box written as (w, l, theta) and as (l, w, theta - pi/2), 0.04 rad apart.
    a = np.array([20.0, 20.0, 5.0, 8.0, 3.0, 4.0, 0.76], np.float32)
    b = np.array([20.0, 20.0, 5.0, 3.0, 8.0, 4.0, 0.80 - np.pi / 2], np.float32)
    got = jax.device_get(fuse_boxes_3d(np.stack([a, b]), np.array([0.6, 0.6], np.float32), 0.5, 2))
    assert got["counts"][0] == 2
    np.testing.assert_allclose(got["boxes"][0], [20.0, 20.0, 5.0, 8.0, 3.0, 4.0, 0.78], atol=1e-5)
    assert float(rotated_iou_3d(got["boxes"][:1], a[None])[0, 0]) > 0.95


def test_nearest_parameterisation_is_the_same_box_with_the_nearest_yaw():
    rng = np.random.default_rng(0)
    boxes = oracles.random_boxes(rng, 50)
    boxes[:, 6] = rng.uniform(-6, 6, 50)
    ref = rng.uniform(-3, 3, 50)
    out = nearest_parameterisation(boxes, ref)
    assert isinstance(out, np.ndarray)
    assert np.all((out[:, 6] - ref >= -np.pi / 4 - 1e-9) & (out[:, 6] - ref < np.pi / 4 + 1e-9))
    for box, form, r in zip(boxes, out, ref):
        np.testing.assert_allclose(form, _aligned64(box, r), atol=1e-9)
        assert oracles.same_physical_boxes(form[None], box[None], 1e-6)


def test_invalid_and_minus_inf_boxes_take_no_part_and_jit_traces():
    boxes = np.array([[10.0, 10.0, 5.0, 4.0, 2.0, 3.0, 0.0]] * 3, np.float32)
    scores = np.array([0.5, -np.inf, 0.9], np.float32)
    valid = np.array([True, True, False])
    got = jax.device_get(fuse_boxes_3d(boxes, scores, 0.3, 3, num_views=2, valid=valid))
    assert got["valid"].tolist() == [True, False, False] and got["counts"][0] == 1
    np.testing.assert_allclose(got["scores"][0], 0.25)
    jitted = jax.jit(lambda b, s: fuse_boxes_3d(b, s, 0.3, 3, num_views=2)["scores"])
    np.testing.assert_allclose(jitted(boxes, np.array([0.5, 0.5, 0.5], np.float32))[0], 0.5)


def test_empty_input_and_bad_num_views():
    got = fuse_boxes_3d(np.zeros((0, 7), np.float32), np.zeros((0,), np.float32), 0.3, 4)
    assert got["boxes"].shape == (4, 7) and not bool(got["valid"].any())
    with pytest.raises(ValueError, match="num_views"):
        fuse_boxes_3d(np.zeros((1, 7), np.float32) + 1, np.ones((1,), np.float32), 0.3, 4, num_views=0)
