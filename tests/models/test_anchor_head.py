"""Anchor RPN head: parameter count, outputs, matching (float64 oracle), sampling, targets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.boxes import box_corners_bev
from nerfrpn_jax.models import anchor_head as ah
from nerfrpn_jax.models import anchor_targets as at
from nerfrpn_jax.models import anchors as an
from nerfrpn_jax.models import box_coder
from nerfrpn_jax.models.parameters import count_parameters
from tests.boxes.oracles import same_physical_boxes

SHAPES = [(4, 4, 2), (2, 2, 1), (1, 1, 1), (1, 1, 1)]


def test_param_count_at_paper_width():
    feats = [jax.ShapeDtypeStruct((1, n, n, n, 256), jnp.float32) for n in (4, 2, 1, 1)]
    shapes = jax.eval_shape(ah.AnchorHead(width=256).init, jax.random.key(0), feats)
    assert count_parameters(shapes) == 7_108_981


def test_forward_shapes_and_init():
    head = ah.AnchorHead(width=8, num_convs=2, lowering="lax")
    feats = [jnp.ones((2,) + s + (8,)) for s in SHAPES]
    outs, variables = jax.jit(head.init_with_output)(jax.random.key(0, impl="rbg"), feats)
    for s, o in zip(SHAPES, outs):
        assert o["logits"].shape == (2,) + s + (13,)
        assert o["deltas"].shape == (2,) + s + (13, 8)
    logits, deltas = ah.flatten_outputs(outs)
    n = sum(np.prod(s) for s in SHAPES) * 13
    assert logits.shape == (2, n) and deltas.shape == (2, n, 8)
    p = variables["params"]
    assert all(float(jnp.abs(p[k]["bias"]).max()) == 0.0 for k in p)
    kernel = np.asarray(p["tower_0"]["kernel"]).ravel()
    assert 0.008 < kernel.std() < 0.012 and abs(kernel.mean()) < 0.002
    with pytest.raises(ValueError, match="expected features"):
        head.apply(variables, [jnp.ones((2, 4, 4, 2, 6))])


# ----------------------------------------------------------------------------------------
# Matching against a float64 numpy oracle


def _np_hull(boxes):
    corners = np.asarray(box_corners_bev(boxes.astype(np.float32)), np.float64)
    z0 = boxes[:, 2] - boxes[:, 5] / 2
    z1 = boxes[:, 2] + boxes[:, 5] / 2
    return np.concatenate([corners.min(1), z0[:, None], corners.max(1), z1[:, None]], -1)


def _np_aligned_iou(a, b):
    lo = np.maximum(a[:, None, :3], b[None, :, :3])
    hi = np.minimum(a[:, None, 3:], b[None, :, 3:])
    inter = np.prod(np.clip(hi - lo, 0, None), -1)
    va = np.prod(a[:, 3:] - a[:, :3], -1)
    vb = np.prod(b[:, 3:] - b[:, :3], -1)
    return inter / (va[:, None] + vb[None, :] - inter)


def _oracle_labels(anchors, valid, gt, gt_mask, pos=0.35, neg=0.2):
    anchors = np.asarray(anchors, np.float64)
    labels = np.full(len(anchors), -1)
    gt = gt[gt_mask]
    if len(gt) == 0:
        labels[valid] = 0
        return labels
    iou = _np_aligned_iou(anchors, _np_hull(gt))
    iou[~valid] = -1
    best = iou.max(1)
    labels[best < neg] = 0
    labels[best >= pos] = 1
    for j in range(len(gt)):
        col = iou[:, j]
        if col.max() > 0:
            labels[np.abs(col - col.max()) <= 1e-6 * col.max()] = 1
    labels[~valid] = -1
    return labels


@pytest.fixture(scope="module")
def small_case():
    anchors = jnp.concatenate(an.pyramid_anchors(SHAPES))
    n = anchors.shape[0]
    valid = np.ones(n, bool)
    valid[13 * 8 : 13 * 12] = False  # a few padding cells of level 0
    gt = np.array([
        [2.0, 2.0, 2.0, 8.0, 8.0, 8.0, 0.0],      # exactly the first level-0 anchor
        [4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 0.0],      # tiny: 8 level-0 anchors tie (IoU 0.125)
        [9.0, 7.0, 5.0, 10.0, 5.0, 6.0, 0.7],     # yawed
        [20.0, 20.0, 12.0, 30.0, 12.0, 20.0, -1.2],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],      # padding row
    ], np.float32)
    gt_mask = np.array([True, True, True, True, False])
    return anchors, valid, gt, gt_mask


_match = jax.jit(at.match_anchors)


def test_matching_against_oracle(small_case):
    anchors, valid, gt, gt_mask = small_case
    labels, matched, max_iou = _match(anchors, valid, gt, gt_mask)
    expected = _oracle_labels(anchors, valid, gt, gt_mask)
    np.testing.assert_array_equal(np.asarray(labels), expected)
    labels = np.asarray(labels)
    assert labels[0] == 1 and float(max_iou[0]) == pytest.approx(1.0)
    iou = _np_aligned_iou(np.asarray(anchors, np.float64), _np_hull(gt[gt_mask]))
    tiny_best = np.flatnonzero(np.isclose(iou[:, 1], iou[:, 1].max()) & valid)
    assert len(tiny_best) >= 2 and np.all(labels[tiny_best] == 1)  # ties all positive
    assert np.all(labels[~valid] == -1)
    ok = labels != -1
    np.testing.assert_array_equal(np.asarray(matched)[ok & (iou.max(1) > 0)],
                                  iou.argmax(1)[ok & (iou.max(1) > 0)])
    # Only padding GT: every valid anchor is negative.
    labels, _, _ = _match(anchors, valid, gt, np.zeros(5, bool))
    np.testing.assert_array_equal(np.asarray(labels), np.where(valid, 0, -1))


def test_matching_without_gt_rows(small_case):
    anchors, valid, _, _ = small_case
    labels, _, _ = _match(anchors, valid, np.zeros((0, 7), np.float32), np.zeros(0, bool))
    np.testing.assert_array_equal(np.asarray(labels), np.where(valid, 0, -1))


# ----------------------------------------------------------------------------------------
# Sampling

_sample = jax.jit(at.sample_anchors, static_argnames=("num_samples", "positive_fraction"))


def _labels(n_pos, n_neg, n_ign, seed=0):
    labels = np.array([1] * n_pos + [0] * n_neg + [-1] * n_ign, np.int32)
    return np.random.default_rng(seed).permutation(labels)


@pytest.mark.parametrize("n_pos,n_neg,exp_pos,exp_neg", [
    (300, 500, 128, 128), (10, 500, 10, 246), (5, 20, 5, 20), (0, 400, 0, 256)])
def test_sampler_balance(n_pos, n_neg, exp_pos, exp_neg):
    labels = _labels(n_pos, n_neg, 1000 - n_pos - n_neg)
    idx, is_pos, valid = (np.asarray(x) for x in _sample(jax.random.key(0), labels))
    assert idx.shape == is_pos.shape == valid.shape == (256,)
    assert is_pos.sum() == exp_pos and (valid & ~is_pos).sum() == exp_neg
    assert np.all(labels[idx[is_pos]] == 1) and np.all(labels[idx[valid & ~is_pos]] == 0)
    assert len(set(idx[valid].tolist())) == valid.sum()  # no anchor drawn twice


def test_sampler_is_seeded():
    labels = _labels(300, 500, 200)
    a = _sample(jax.random.key(1), labels)
    b = _sample(jax.random.key(1), labels)
    c = _sample(jax.random.key(2), labels)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    assert not np.array_equal(np.asarray(a[0]), np.asarray(c[0]))
    # Every positive is drawn with the same probability: over many keys, roughly uniform.
    counts = np.zeros(len(labels))
    for key in jax.random.split(jax.random.key(3), 200):
        idx, pos, _ = _sample(key, labels)
        counts[np.asarray(idx)[np.asarray(pos)]] += 1
    freq = counts[labels == 1] / 200
    assert abs(freq.mean() - 128 / 300) < 1e-6 and freq.min() > 0.25 and freq.max() < 0.6


def test_anchor_targets_decode_to_matched_gt(small_case):
    anchors, valid, gt, gt_mask = small_case
    batch_valid = np.stack([valid, np.ones_like(valid)])
    batch_gt = np.stack([gt, np.roll(gt, 1, axis=0)])
    batch_mask = np.stack([gt_mask, np.roll(gt_mask, 1)])
    targets = jax.jit(at.anchor_targets)(jax.random.key(0), anchors, batch_valid, batch_gt, batch_mask)
    pos = np.asarray(targets["is_positive"])
    assert pos.sum(1).min() > 0 and np.asarray(targets["valid"]).sum(1).max() <= 256
    idx = np.asarray(targets["indices"])
    decoded = jax.jit(box_coder.decode_deltas)(targets["deltas"], jnp.asarray(anchors)[idx])
    gt_pos = np.asarray(targets["gt_boxes"])[pos]
    assert same_physical_boxes(np.asarray(decoded)[pos], gt_pos, 1e-3)
    assert not same_physical_boxes(np.asarray(decoded)[pos] * [1, 1, 1, 1.01, 1, 1, 1], gt_pos, 1e-3)
    labels = np.stack([np.asarray(_match(anchors, v, g, m)[0])
                       for v, g, m in zip(batch_valid, batch_gt, batch_mask)])
    assert np.all(np.take_along_axis(labels, idx, 1)[pos] == 1)


def test_sampler_rejects_bad_fraction():
    with pytest.raises(ValueError, match="positive_fraction"):
        at.sample_anchors(jax.random.key(0), _labels(5, 5, 0), num_samples=4, positive_fraction=0.1)

