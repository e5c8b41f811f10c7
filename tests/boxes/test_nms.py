import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.boxes import batched_nms_3d, nms_3d
from tests.boxes import oracles


def _iou64(boxes):
    n = len(boxes)
    iou = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            iou[i, j] = iou[j, i] = oracles.iou3d_shapely(boxes[i], boxes[j])
    np.fill_diagonal(iou, 1.0)
    return iou


def _clustered(rng, n, num_objects=6):
    centres = oracles.random_boxes(rng, num_objects, extent=40, size=(3, 10))
    boxes = centres[rng.integers(0, num_objects, n)]
    boxes[:, :3] += rng.normal(0, 1.0, (n, 3))
    boxes[:, 3:6] *= rng.uniform(0.7, 1.3, (n, 3))
    boxes[:, 6] += rng.normal(0, 0.3, n)
    return boxes


@pytest.fixture(scope="module")
def scenes():
    rng = np.random.default_rng(0)
    out = []
    for kind, n in (("random", 120), ("clustered", 120), ("random", 40)):
        boxes = (oracles.random_boxes(rng, n, extent=25) if kind == "random" else _clustered(rng, n))
        boxes = boxes.astype(np.float32)
        scores = rng.uniform(size=n).astype(np.float32)
        scores[: n // 10] = scores[n // 10]  # ties: lower index first
        out.append((boxes, scores, _iou64(boxes.astype(np.float64))))
    return out


@pytest.mark.parametrize("threshold", [0.1, 0.3, 0.6])
@pytest.mark.parametrize("neighbours", [32, 4])
def test_matches_float64_greedy_loop(scenes, threshold, neighbours):
    for boxes, scores, iou in scenes:
        expected = oracles.greedy_nms64(iou, scores, threshold)
        idx, valid = nms_3d(boxes, scores, threshold, len(boxes), neighbours=neighbours)
        assert list(np.asarray(idx)[np.asarray(valid)]) == expected
        assert not np.asarray(valid)[len(expected):].any()


def test_max_output_truncates_in_score_order(scenes):
    boxes, scores, iou = scenes[0]
    expected = oracles.greedy_nms64(iou, scores, 0.1)
    idx, valid = nms_3d(boxes, scores, 0.1, 7)
    assert idx.shape == (7,) and valid.shape == (7,)
    assert list(np.asarray(idx)) == expected[:7] and bool(valid.all())


def test_invalid_and_minus_inf_boxes_never_kept(scenes):
    boxes, scores, iou = scenes[1]
    scores = scores.copy()
    scores[5] = -np.inf
    valid_in = np.ones(len(boxes), bool)
    valid_in[::3] = False
    keep_scores = np.where(valid_in, scores, -np.inf)
    expected = oracles.greedy_nms64(iou, keep_scores, 0.3)
    idx, valid = nms_3d(boxes, scores, 0.3, len(boxes), valid=valid_in)
    got = list(np.asarray(idx)[np.asarray(valid)])
    assert got == expected and 5 not in got and not any(i % 3 == 0 for i in got)


def test_batched_groups_do_not_suppress_each_other(scenes):
    boxes, scores, iou = scenes[1]
    groups = np.arange(len(boxes)) % 3
    expected = oracles.greedy_nms64(iou, scores, 0.2, groups)
    idx, valid = batched_nms_3d(boxes, scores, groups, 0.2, len(boxes))
    assert list(np.asarray(idx)[np.asarray(valid)]) == expected
    # identical boxes in two groups both survive
    two = np.repeat(boxes[:1], 2, 0)
    idx, valid = batched_nms_3d(two, np.array([0.9, 0.8]), np.array([0, 1]), 0.1, 2)
    assert np.asarray(valid).all()


def test_jit_and_vmap_compatible(scenes):
    boxes, scores, iou = scenes[2]
    fn = jax.jit(lambda b, s: nms_3d(b, s, 0.1, 16))
    idx, valid = fn(jnp.asarray(boxes), jnp.asarray(scores))
    expected = oracles.greedy_nms64(iou, scores, 0.1)[:16]
    assert list(np.asarray(idx)[np.asarray(valid)]) == expected
    stacked = jax.vmap(fn)(jnp.stack([boxes, boxes]), jnp.stack([scores, scores]))
    np.testing.assert_array_equal(np.asarray(stacked[0][1]), np.asarray(idx))


def test_empty_and_bad_input():
    idx, valid = nms_3d(np.zeros((0, 7), np.float32), np.zeros((0,), np.float32), 0.1, 4)
    assert idx.shape == (4,) and not np.asarray(valid).any()
    good = np.tile(np.array([0, 0, 0, 1, 1, 1, 0], np.float32), (3, 1))
    with pytest.raises(ValueError, match="scores: expected shape"):
        nms_3d(good, np.zeros(2), 0.1, 3)
    with pytest.raises(ValueError, match="NaN or \\+inf at index 1"):
        nms_3d(good, np.array([0.1, np.nan, 0.2]), 0.1, 3)
    bad = good.copy()
    bad[2, 5] = -1
    with pytest.raises(ValueError, match="box 2"):
        nms_3d(bad, np.zeros(3), 0.1, 3)
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 7\)"):
        nms_3d(good[:, :6], np.zeros(3), 0.1, 3)
