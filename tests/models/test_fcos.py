"""FCOS head: parameter counts, GroupNorm rule, outputs, locations, targets (oracle, round trip)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfrpn_jax.boxes import box_corners_bev
from nerfrpn_jax.models import fcos_head as fh
from nerfrpn_jax.models import fcos_targets as ft
from nerfrpn_jax.models.parameters import count_parameters
from tests.boxes.oracles import same_physical_boxes

SHAPES = [(8, 8, 4), (4, 4, 2), (2, 2, 1), (1, 1, 1)]
STRIDES = (4, 8, 16, 32)


@pytest.mark.parametrize("num_scales,expected", [(None, 14_231_054), (5, 14_231_055)])
def test_param_count_at_paper_width(num_scales, expected):
    feats = [jax.ShapeDtypeStruct((1, n, n, n, 256), jnp.float32) for n in (4, 2, 1, 1)]
    head = fh.FCOSHead(width=256, num_scales=num_scales)
    assert count_parameters(jax.eval_shape(head.init, jax.random.key(0), feats)) == expected


def test_group_norm_rule():
    assert [fh.default_num_groups(w) for w in (256, 96, 64, 48, 16, 8, 12)] == [32, 32, 32, 16, 16, 8, 4]
    feats = [jnp.ones((1,) + s + (8,)) for s in SHAPES]
    with pytest.raises(ValueError, match="num_groups=3 does not divide width=8"):
        fh.FCOSHead(width=8, num_groups=3).init(jax.random.key(0), feats)
    with pytest.raises(ValueError, match="num_scales=3 < num_levels=4"):
        fh.FCOSHead(width=8, num_scales=3).init(jax.random.key(0), feats)


def test_forward_outputs_and_init():
    shapes = SHAPES[:2]
    head = fh.FCOSHead(width=8, num_convs=1, num_levels=2, lowering="lax")
    rng = np.random.default_rng(0)
    feats = [rng.normal(size=(2,) + s + (8,)).astype(np.float32) for s in shapes]
    outs, variables = jax.jit(head.init_with_output)(jax.random.key(0, impl="rbg"), feats)
    for s, o in zip(shapes, outs):
        assert o["cls_logits"].shape == (2,) + s and o["centerness_logits"].shape == (2,) + s
        assert o["box"].shape == (2,) + s + (8,)
        assert float(o["box"][..., :6].min()) >= 0.0
    p = variables["params"]
    np.testing.assert_allclose(p["cls_logits"]["bias"], [-math.log(99.0)], rtol=1e-6)
    np.testing.assert_array_equal(p["scales"], np.ones(2))
    assert float(jnp.abs(p["bbox_pred"]["bias"]).max()) == 0.0
    kernel = np.asarray(p["bbox_tower_conv_0"]["kernel"]).ravel()
    assert 0.008 < kernel.std() < 0.012
    cls, box, ctr = fh.flatten_outputs(outs)
    n = sum(int(np.prod(s)) for s in shapes)
    assert cls.shape == (2, n) and box.shape == (2, n, 8) and ctr.shape == (2, n)
    np.testing.assert_array_equal(box[:, : np.prod(shapes[0])], outs[0]["box"].reshape(2, -1, 8))


def test_locations():
    loc = np.asarray(fh.level_locations((3, 2, 1), 8))
    assert loc.shape == (3, 2, 1, 3)
    np.testing.assert_array_equal(loc[2, 1, 0], [20, 12, 4])
    locs, strides, ranges = ft.pyramid_locations(SHAPES, STRIDES)
    assert locs.shape == (sum(int(np.prod(s)) for s in SHAPES), 3)
    np.testing.assert_array_equal(np.asarray(strides)[-1], 32.0)
    np.testing.assert_array_equal(np.asarray(ranges)[-1], [64.0, np.inf])
    np.testing.assert_array_equal(np.asarray(locs)[-1], [16, 16, 16])
    with pytest.raises(ValueError, match="size ranges"):
        ft.pyramid_locations(SHAPES, STRIDES, ft.PAPER_SIZE_RANGES[:3])


# ----------------------------------------------------------------------------------------
# Targets


def _random_gt(rng, m, scene=(32.0, 32.0, 16.0)):
    scene = np.asarray(scene)
    size = rng.uniform(2, 30, (m, 3)) * [1, 1, 0.6]
    centre = rng.uniform(0.2, 0.8, (m, 3)) * scene
    yaw = rng.uniform(-math.pi, math.pi, m)
    yaw[: m // 4] = rng.choice([0.0, math.pi / 2, -math.pi / 2], m // 4)
    return np.concatenate([centre, size, yaw[:, None]], -1).astype(np.float32)


def _np_hulls(gt):
    corners = np.asarray(box_corners_bev(gt), np.float64)
    z0, z1 = gt[:, 2] - gt[:, 5] / 2, gt[:, 2] + gt[:, 5] / 2
    return np.concatenate([corners.min(1), z0[:, None], corners.max(1), z1[:, None]], -1)


def _oracle_assign(locs, strides, ranges, valid, gt, gt_mask, radius=1.5):
    """Plain loops in float64: label and assigned GT index per location (-1: negative)."""
    hulls = _np_hulls(gt)
    out = np.full(len(locs), -1)
    for n, (p, s, (lo, hi)) in enumerate(zip(np.asarray(locs, np.float64), np.asarray(strides),
                                             np.asarray(ranges))):
        if not valid[n]:
            continue
        best, best_vol = -1, np.inf
        for j, h in enumerate(hulls):
            if not gt_mask[j]:
                continue
            c = (h[:3] + h[3:]) / 2
            region_lo = np.maximum(c - radius * s, h[:3])
            region_hi = np.minimum(c + radius * s, h[3:])
            if not (np.all(p > region_lo) and np.all(p < region_hi)):
                continue
            d = np.concatenate([p - h[:3], h[3:] - p])
            if not lo <= d.max() <= hi:
                continue
            vol = np.prod(h[3:] - h[:3])
            if vol < best_vol:
                best, best_vol = j, vol
        out[n] = best
    return out


_assign = jax.jit(ft.fcos_targets)


@pytest.fixture(scope="module")
def targets_case():
    rng = np.random.default_rng(0)
    locs, strides, ranges = ft.pyramid_locations(SHAPES, STRIDES)
    n = locs.shape[0]
    gt = np.stack([_random_gt(rng, 12), _random_gt(rng, 12)])
    gt_mask = np.ones((2, 12), bool)
    gt_mask[1, 8:] = False
    gt[1, 8:] = 0.0
    valid = np.ones((2, n), bool)
    valid[1] = np.asarray(locs)[:, 0] < 20  # scene 1 is padded beyond x = 20
    targets = _assign(locs, strides, ranges, valid, gt, gt_mask)
    return locs, strides, ranges, valid, gt, gt_mask, jax.tree.map(np.asarray, targets)


def test_targets_match_oracle(targets_case):
    locs, strides, ranges, valid, gt, gt_mask, targets = targets_case
    for b in range(2):
        expected = _oracle_assign(locs, strides, ranges, valid[b], gt[b], gt_mask[b])
        np.testing.assert_array_equal(targets["labels"][b], expected >= 0)
        np.testing.assert_array_equal(targets["matched"][b][expected >= 0], expected[expected >= 0])
    assert targets["labels"].sum() > 20
    assert not targets["labels"][1][~valid[1]].any()
    assert np.all(targets["matched"][1][targets["labels"][1]] < 8)


def test_targets_decode_to_gt_at_every_positive(targets_case):
    locs, strides, _, _, gt, _, targets = targets_case
    pos = targets["labels"]
    boxes = fh.decode_boxes(targets["box"], locs[None], strides[None])
    matched = np.take_along_axis(gt, targets["matched"][..., None], axis=1)
    assert same_physical_boxes(np.asarray(boxes)[pos], matched[pos], 1e-3)
    assert not same_physical_boxes(np.asarray(boxes)[pos] + [0, 0, 0, 0, 0, 0, 0.01], matched[pos], 1e-3)


def test_centerness_target(targets_case):
    *_, targets = targets_case
    pos = targets["labels"]
    d = targets["box"][..., :6]
    lo, hi = np.minimum(d[..., :3], d[..., 3:]), np.maximum(d[..., :3], d[..., 3:])
    expected = np.sqrt(np.prod(lo / np.where(hi > 0, hi, 1), -1))
    np.testing.assert_allclose(targets["centerness"][pos], expected[pos], rtol=1e-5)
    assert np.all(targets["centerness"][~pos] == 0)
    np.testing.assert_allclose(ft.centerness_target(jnp.array([1.0, 2, 3, 1, 4, 1])),
                               math.sqrt(1 * 0.5 * 1 / 3), rtol=1e-6)


def test_no_gt_boxes_means_no_positives():
    locs, strides, ranges = ft.pyramid_locations(SHAPES, STRIDES)
    n = locs.shape[0]
    out = _assign(locs, strides, ranges, np.ones((1, n), bool), np.zeros((1, 0, 7), np.float32),
                  np.zeros((1, 0), bool))
    assert not np.asarray(out["labels"]).any() and out["box"].shape == (1, n, 8)
