"""Post-processing on hand-built outputs: padding, the out-of-scene and tiny-box filters (boxes
and scores together), per-level vs cross-level NMS, ordering and static sizes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.models import anchors as an
from nerfrpn_jax.models import fcos_targets as ft
from nerfrpn_jax.models import postprocess as pp

SHAPES = [(4, 4, 2), (2, 2, 1), (1, 1, 1), (1, 1, 1)]
STRIDES = (4, 8, 16, 32)
K = 16


def _logit(p):
    return math.log(p / (1 - p))


@pytest.fixture(scope="module")
def anchor_result():
    """Scene 0 holds: a(0.95) on level 0 and its duplicate b(0.90) on level 0 (suppressed),
    c(0.85) on level 1 overlapping a (other level: kept), d(0.99) on a padding cell, e(0.97)
    centred outside the scene, f(0.93) tiny. Scene 1 has nothing above the background."""
    levels = an.pyramid_anchors(SHAPES)
    sizes = [int(a.shape[0]) for a in levels]
    anchors = jnp.concatenate(levels)
    n = anchors.shape[0]
    logits = np.full((2, n), -8.0, np.float32)
    deltas = np.zeros((2, n, 8), np.float32)
    deltas[..., 6], deltas[..., 7] = 0.5, -0.5  # decoded box = the anchor's own box
    a, b, c = 0, 13 * 1, sizes[0]  # level-0 cell 0 and cell 1 (along z), level-1 cell 0
    d, e, f = 13 * 31, 13 * 24, 13 * 8
    for i, p in ((a, 0.95), (b, 0.90), (c, 0.85), (d, 0.99), (e, 0.97), (f, 0.93)):
        logits[0, i] = _logit(p)
    deltas[0, b, 2] = -0.5  # shift b down by half a (level-0) anchor height onto a
    deltas[0, c, :6] = [-0.125] * 3 + [math.log(0.5)] * 3  # c: exactly a's box, on level 1
    deltas[0, e, 0] = 20.0  # centre far beyond the scene in x
    deltas[0, f, 3:6] = -20.0  # tiny
    valid = np.ones((2, n), bool)
    valid[0, d] = False
    scene = np.array([[16, 16, 8], [16, 16, 8]], np.float32)
    out = jax.jit(lambda lg, dl: pp.anchor_proposals(lg, dl, anchors, valid, scene, sizes,
                                                   pre_nms_top_k=8, post_nms_top_k=K,
                                                   nms_iou=0.3))(logits, deltas)
    return jax.tree.map(np.asarray, out), anchors


def test_anchor_proposals_filters_and_nms(anchor_result):
    out, anchors = anchor_result
    assert out["boxes"].shape == (2, K, 7) and out["scores"].shape == (2, K)
    top = out["scores"][0][out["valid"][0]]
    # a and c survive first; everything else is background (sigmoid(-8)).
    np.testing.assert_allclose(top[:2], [0.95, 0.85], rtol=1e-5)
    assert np.all(top[2:] < 0.01)
    assert np.all(np.diff(top) <= 0)
    np.testing.assert_array_equal(out["levels"][0][:2], [0, 1])
    a = np.asarray(anchors[0])
    np.testing.assert_allclose(out["boxes"][0, 0], np.r_[(a[:3] + a[3:]) / 2, a[3:] - a[:3], 0.0], atol=1e-4)
    # Scores stay attached to their boxes: no filtered score (0.99, 0.97, 0.93, 0.90) remains.
    for p in (0.99, 0.97, 0.93, 0.90):
        assert not np.any(np.isclose(out["scores"][0], p, atol=1e-4))
    centres = out["boxes"][..., :3][out["valid"]]
    assert np.all(centres >= 0) and np.all(centres <= [16, 16, 8])
    assert np.all(out["boxes"][..., 3:6][out["valid"]] >= 1e-3)
    assert np.all(out["boxes"][~out["valid"]] == 0) and np.all(out["scores"][~out["valid"]] == 0)


def test_anchor_proposals_rejects_bad_level_sizes():
    with pytest.raises(ValueError, match="do not sum"):
        pp.anchor_proposals(jnp.zeros((1, 10)), jnp.zeros((1, 10, 8)), jnp.zeros((10, 6)),
                            jnp.ones((1, 10), bool), jnp.ones((1, 3)), [4, 4])


def test_fcos_proposals_cross_level_nms_and_score():
    locs, strides, _ = ft.pyramid_locations(SHAPES, STRIDES)
    sizes = [int(np.prod(s)) for s in SHAPES]
    n = locs.shape[0]
    cls = np.full((1, n), -9.0, np.float32)
    ctr = np.zeros((1, n), np.float32)
    box = np.zeros((1, n, 8), np.float32)
    box[..., :6], box[..., 6], box[..., 7] = 1.0, 0.5, -0.5  # a cube of 2 strides about the location
    lv1 = sizes[0]  # level-1 cell 0: location (4, 4, 4), stride 8
    cls[0, 0], ctr[0, 0] = _logit(0.9), _logit(0.4)  # level 0, location (2, 2, 2), stride 4
    box[0, 0, :6] = [1.5, 1.5, 1.5, 0.5, 0.5, 0.5]  # -> hull [-4, 4]^3 voxels
    cls[0, lv1], ctr[0, lv1] = _logit(0.8), _logit(0.8)  # level 1, (4, 4, 4), stride 8: same hull
    box[0, lv1, :6] = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    cls[0, 5], ctr[0, 5] = _logit(0.7), _logit(0.7)  # level 0, distinct box, on padding
    valid = np.ones((1, n), bool)
    valid[0, 5] = False
    out = jax.jit(lambda c, b, t: pp.fcos_proposals(c, b, t, locs, strides, valid, np.array([[16.0, 16, 8]]),
                                                  sizes, pre_nms_top_k=8, post_nms_top_k=K,
                                                  nms_iou=0.5))(cls, box, ctr)
    out = jax.tree.map(np.asarray, out)
    scores = out["scores"][0][out["valid"][0]]
    # The level-1 box (sqrt(0.64) = 0.8) beats the identical level-0 box (sqrt(0.36) = 0.6),
    # which one cross-level NMS removes; the padded location never appears.
    assert scores[0] == pytest.approx(0.8, rel=1e-5) and out["levels"][0, 0] == 1
    assert not np.any(np.isclose(scores, 0.6, atol=1e-4))
    assert not np.any(np.isclose(scores, 0.7, atol=1e-4))
    np.testing.assert_allclose(out["boxes"][0, 0], [0, 0, 0, 8, 8, 8, 0], atol=1e-4)
