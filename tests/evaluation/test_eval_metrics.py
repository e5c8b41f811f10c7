"""evaluate_proposals on hand-worked scenes.

Boxes are axis-aligned (theta = 0) and differ only along x unless said otherwise (y and z
span [0, 1]), so every IoU is a ratio of interval lengths, worked out in the comments. The
IoU function is a float64 numpy oracle, so IoUs like 0.5 and 0.25 are exact.
"""

import json
import math

import numpy as np
import pytest
import shapely

from nerfrpn_jax.boxes import rotated_iou_3d
from nerfrpn_jax.evaluation import AR_THRESHOLDS, evaluate_proposals


def box(x0, x1, y0=0.0, y1=1.0, z0=0.0, z1=1.0, theta=0.0):
    """(x, y, z, w, l, h, theta) of the box [x0, x1] x [y0, y1] x [z0, z1]."""
    return [(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, x1 - x0, y1 - y0, z1 - z0, theta]


def boxes(*intervals):
    return np.array([box(*iv) for iv in intervals], np.float64).reshape(-1, 7)


def aligned_iou_f64(a, b):
    """Float64 IoU of theta = 0 boxes: (N, 7) x (M, 7) -> (N, M)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert np.all(a[:, 6] == 0) and np.all(b[:, 6] == 0)
    lo_a, hi_a = a[:, :3] - a[:, 3:6] / 2, a[:, :3] + a[:, 3:6] / 2
    lo_b, hi_b = b[:, :3] - b[:, 3:6] / 2, b[:, :3] + b[:, 3:6] / 2
    edge = np.minimum(hi_a[:, None], hi_b[None]) - np.maximum(lo_a[:, None], lo_b[None])
    inter = np.prod(np.clip(edge, 0, None), axis=-1)
    vol_a, vol_b = np.prod(a[:, 3:6], -1), np.prod(b[:, 3:6], -1)
    return inter / (vol_a[:, None] + vol_b[None] - inter)


def evaluate(pred, scores, gts, **kw):
    kw.setdefault("iou_fn", aligned_iou_f64)
    kw.setdefault("top_ks", (2500,))
    return evaluate_proposals(pred, [np.asarray(s, np.float64) for s in scores], gts, **kw)


def test_oracle_iou_values_used_below():
    assert aligned_iou_f64(boxes((0, 1)), boxes((0, 2), (0, 4))).tolist() == [[0.5, 0.25]]
    assert aligned_iou_f64(boxes((0.5, 3)), boxes((0, 2), (2, 4))).tolist() == [[0.5, 2 / 7]]
    assert aligned_iou_f64(boxes((3.5, 6)), boxes((2, 4))).tolist() == [[0.125]]


def test_duplicates_and_iou_exactly_at_threshold():
    # GT g0 = [0, 1], g1 = [10, 11]. p0 = g0 (.9), p1 = g0 again (.8), p2 = [10, 12] (.7):
    # IoU(p2, g1) = 1/2 exactly.
    # Recall: g0 <- p0 (1.0), g1 <- p2 (0.5); 0.5 >= 0.5 so recall_50 = 1.
    # AP_50: p0 TP, p1 FP (g0 used), p2 FP (0.5 is not > 0.5) -> 1/2 * 1 = 0.5.
    # AP_25: TP, FP, TP -> recall .5, .5, 1; precision 1, 1/2, 2/3 -> .5 * 1 + .5 * 2/3.
    # AR: g0 counts at all 15 thresholds, g1 at 0.25 ... 0.5 (6) -> 21 / 30.
    m = evaluate([boxes((0, 1), (0, 1), (10, 12))], [[0.9, 0.8, 0.7]], [boxes((0, 1), (10, 11))])
    assert m["recall_25"] == 1.0 and m["recall_50"] == 1.0
    assert m["ap_50"] == 0.5
    assert m["ap_25"] == pytest.approx(0.5 + 0.5 * 2 / 3, abs=1e-12)
    assert m["ar"] == pytest.approx(21 / 30, abs=1e-12)
    assert m["num_gt"] == 2 and m["num_scenes"] == 1 and m["num_proposals"] == 3


def test_iou_exactly_quarter():
    # IoU([0, 4], [0, 1]) = 1/4: counts for recall_25 (>=), not for AP_25 (>).
    m = evaluate([boxes((0, 4))], [[0.9]], [boxes((0, 1))])
    assert m["recall_25"] == 1.0 and m["ap_25"] == 0.0
    assert m["recall_50"] == 0.0 and m["ap_50"] == 0.0


def test_gt_best_matched_by_two_proposals():
    # GT g0 = [0, 2], g1 = [2, 4]. p0 = [0, 2] (.9): IoU (1, 0). p1 = [0.5, 3] (.8): IoU (1/2, 2/7).
    # Recall: g0 <- p0 (1.0); g1 <- p1 (2/7) -> recall_25 = 1, recall_50 = 1/2.
    # AP: p1's argmax GT is g0, already used -> FP at every threshold, although g1 is free:
    # TP, FP -> AP = 1/2 at 0.25 and 0.5.
    m = evaluate([boxes((0, 2), (0.5, 3))], [[0.9, 0.8]], [boxes((0, 2), (2, 4))])
    assert m["recall_25"] == 1.0 and m["recall_50"] == 0.5
    assert m["ap_25"] == 0.5 and m["ap_50"] == 0.5


def test_proposal_best_for_two_gts_matches_one():
    # GT g0 = [0, 2], g1 = [2, 4]. p0 = [0.5, 3] (.9): IoU (1/2, 2/7), the best for both GTs.
    # p1 = [3.5, 6] (.8): IoU (0, 1/8). One-to-one: g0 <- p0 (1/2), g1 <- p1 (1/8), so
    # recall_25 = 1/2 (matching with reuse would give 1).
    # AP_25: p0 TP (g0), p1 FP (1/8) -> 1/2. AP_50: both FP (1/2 is not > 1/2) -> 0.
    m = evaluate([boxes((0.5, 3), (3.5, 6))], [[0.9, 0.8]], [boxes((0, 2), (2, 4))])
    assert m["recall_25"] == 0.5 and m["recall_50"] == 0.5
    assert m["ap_25"] == 0.5 and m["ap_50"] == 0.0
    assert m["per_scene_recall_25"] == [0.5]


def test_top_k_truncation_by_score_not_input_order():
    # GT [0, 1]. Input order: the perfect proposal (score .5), then a miss [5, 6] (score .9).
    # Top 1 is the miss -> recall 0; top 2 -> 1. AP on top 2: FP, TP -> 1 * 1/2.
    pred, scores, gts = [boxes((0, 1), (5, 6))], [[0.5, 0.9]], [boxes((0, 1))]
    m = evaluate(pred, scores, gts, top_ks=(1, 2))
    assert m["recall_50_top1"] == 0.0 and m["recall_50_top2"] == 1.0
    assert m["recall_50"] == 1.0 and m["ar_top1"] == 0.0 and m["ar"] == 1.0
    assert m["ap_50"] == 0.5
    # AP uses the largest K only: with top_ks = (1,) the perfect proposal is never seen.
    m = evaluate(pred, scores, gts, top_ks=(1,))
    assert m["recall_50"] == 0.0 and m["ap_50"] == 0.0 and m["num_proposals"] == 1


def test_equal_scores_keep_input_order_within_a_scene():
    gts = [boxes((0, 1))]
    miss_first = evaluate([boxes((5, 6), (0, 1))], [[0.5, 0.5]], gts, top_ks=(1, 2))
    hit_first = evaluate([boxes((0, 1), (5, 6))], [[0.5, 0.5]], gts, top_ks=(1, 2))
    assert miss_first["recall_50_top1"] == 0.0 and hit_first["recall_50_top1"] == 1.0
    assert miss_first["ap_50"] == 0.5 and hit_first["ap_50"] == 1.0


def test_equal_scores_across_scenes_keep_scene_order():
    # Scene "miss": GT [0, 1], one proposal [5, 6]; scene "hit": GT [0, 1], proposal = GT.
    # Both scores 0.7. Pooled order is by scene: miss first -> FP, TP -> recall 0, 1/2,
    # precision 0, 1/2 -> AP = 1/4; hit first -> TP, FP -> AP = 1/2.
    miss = (boxes((5, 6)), [0.7], boxes((0, 1)))
    hit = (boxes((0, 1)), [0.7], boxes((0, 1)))
    m1 = evaluate(*zip(miss, hit))
    m2 = evaluate(*zip(hit, miss))
    assert m1["ap_50"] == 0.25 and m2["ap_50"] == 0.5
    assert m1["recall_50"] == m2["recall_50"] == 0.5


def test_scene_without_proposals_counts_its_gts_as_missed():
    # Scene 0: 2 GT, no proposals. Scene 1: 1 GT found exactly. Recall 1/3 (the reference
    # would report 1/1); AP: one TP out of 3 GT -> 1/3.
    pred = [np.zeros((0, 7)), boxes((0, 1))]
    m = evaluate(pred, [[], [0.3]], [boxes((0, 1), (3, 4)), boxes((0, 1))])
    assert m["recall_50"] == pytest.approx(1 / 3) and m["ap_50"] == pytest.approx(1 / 3)
    assert m["num_scenes_without_proposals"] == 1 and m["num_gt"] == 3
    assert m["per_scene_num_gt"] == [2, 1] and m["per_scene_recall_50"] == [0.0, 1.0]
    # A bare empty list is accepted for a scene without proposals.
    m2 = evaluate([[], boxes((0, 1))], [[], [0.3]], [boxes((0, 1), (3, 4)), boxes((0, 1))])
    assert m2["recall_50"] == m["recall_50"]


def test_scene_without_gt_adds_false_positives_only():
    # Scene 0: no GT, 2 proposals (.9, .8). Scene 1: 1 GT, exact proposal (.7).
    # Recall 1 (scene 0 adds nothing). AP: FP, FP, TP -> recall 0, 0, 1, precision 0, 0, 1/3.
    pred = [boxes((0, 1), (2, 3)), boxes((0, 1))]
    m = evaluate(pred, [[0.9, 0.8], [0.7]], [np.zeros((0, 7)), boxes((0, 1))])
    assert m["recall_50"] == 1.0 and m["ap_50"] == pytest.approx(1 / 3)
    assert m["num_scenes_without_gt"] == 1 and m["num_scenes_without_proposals"] == 0
    assert math.isnan(m["per_scene_recall_50"][0]) and m["per_scene_recall_50"][1] == 1.0


def test_voc_envelope_end_to_end_on_five_detections():
    # GT [0, 1], [10, 11], [20, 21]. Detections by score: miss, g0, g0 again, g1, g2 ->
    # FP, TP, FP, TP, TP -> AP = 0.6 (worked out in test_eval_average_precision). The input
    # order is shuffled; the scores decide.
    dets = boxes((30, 31), (0, 1), (0, 1), (10, 11), (20, 21))
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    perm = np.array([3, 0, 4, 2, 1])
    m = evaluate([dets[perm]], [scores[perm]], [boxes((0, 1), (10, 11), (20, 21))])
    assert m["ap_50"] == pytest.approx(0.6, abs=1e-12) and m["recall_50"] == 1.0


def test_no_gt_anywhere_gives_nan():
    m = evaluate([boxes((0, 1))], [[0.5]], [np.zeros((0, 7))])
    assert all(math.isnan(m[k]) for k in ("recall_25", "recall_50", "ap_25", "ap_50", "ar"))
    assert m["num_gt"] == 0


def test_paper_keys_and_plain_values():
    gts = [boxes((0, 1), (3, 4))]
    m = evaluate_proposals([boxes((0, 1))], [np.array([0.5])], gts, iou_fn=aligned_iou_f64)
    for k in (300, 1000, 2500):
        for t in ("25", "50"):
            assert m[f"recall_{t}_top{k}"] == 0.5
        assert m[f"ar_top{k}"] == 0.5
    assert m["top_ks"] == [300, 1000, 2500] and m["iou_thresholds"] == [0.25, 0.5]
    assert m["ar_thresholds"] == list(AR_THRESHOLDS) and len(AR_THRESHOLDS) == 15
    assert AR_THRESHOLDS[0] == 0.25 and AR_THRESHOLDS[-1] == 0.95 and 0.5 in AR_THRESHOLDS
    scalars = [v for v in m.values() if not isinstance(v, list)]
    assert all(type(v) in (int, float) for v in scalars)
    assert json.loads(json.dumps(m)) == m


def test_iou_matrix_computed_once_per_scene():
    calls = []

    def counting_iou(a, b):
        calls.append((len(a), len(b)))
        return aligned_iou_f64(a, b)

    pred = [boxes(*[(i, i + 1) for i in range(5)]), np.zeros((0, 7)), boxes((0, 1))]
    scores = [np.arange(5.0), [], [1.0]]
    gts = [boxes((0, 1)), boxes((0, 1)), np.zeros((0, 7))]
    evaluate(pred, scores, gts, top_ks=(1, 3, 4), iou_fn=counting_iou)
    assert calls == [(4, 1)]  # top max(K) = 4 rows; scenes without proposals or GT skip it


# ---------------------------------------------------------------------------- bad input


def _ok():
    return [boxes((0, 1))], [np.array([0.5])], [boxes((0, 1))]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda p, s, g: (p + p, s, g), r"pred_boxes 2, pred_scores 1, gt_boxes 1"),
        (lambda p, s, g: (p, [np.array([0.5, 0.4])], g), r"pred_scores\[0\].*expected 1 scores.*found 2"),
        (lambda p, s, g: (p, [np.array([np.nan])], g), r"pred_scores\[0\].*non-finite"),
        (lambda p, s, g: (p, [np.array([[0.5]])], g), r"pred_scores\[0\].*expected shape \(P,\)"),
        (
            lambda p, s, g: ([np.zeros((1, 6))], s, g),
            r"pred_boxes\[0\].*expected shape \(\.\.\., 7\), found \(1, 6\)",
        ),
        (lambda p, s, g: (p, s, [np.zeros((1, 1, 7))]), r"gt_boxes\[0\].*expected shape \(N, 7\)"),
        (lambda p, s, g: (p, s, [boxes((1, 0))]), r"gt_boxes\[0\].*negative size"),
        (
            lambda p, s, g: (p + [np.full((1, 7), np.inf)], s + s, g + g),
            r"pred_boxes\[1\] \(scene 1\).*non-finite",
        ),
    ],
)
def test_bad_inputs(change, message):
    with pytest.raises(ValueError, match=message):
        evaluate(*change(*_ok()))


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(top_ks=()), "top_ks"),
        (dict(top_ks=(0, 5)), "top_ks"),
        (dict(top_ks=(5, 5)), "top_ks"),
        (dict(top_ks=(2.5,)), "top_ks"),
        (dict(iou_thresholds=(0.0,)), "iou_thresholds"),
        (dict(iou_thresholds=(0.5, 0.501)), "duplicate"),
        (
            dict(iou_fn=lambda a, b: np.zeros((2, 2))),
            r"scene 0: iou_fn returned shape \(2, 2\), expected \(1, 1\)",
        ),
        (
            dict(iou_fn=lambda a, b: np.full((1, 1), 50.0)),
            r"scene 0: iou_fn returned values outside \[0, 1\]",
        ),
    ],
)
def test_bad_options(kw, message):
    with pytest.raises(ValueError, match=message):
        evaluate(*_ok(), **kw)


# ------------------------------------------------------- the default IoU is rotated 3D IoU


def _rect(b):
    c, s = math.cos(b[6]), math.sin(b[6])
    hw, hl = b[3] / 2, b[4] / 2
    local = ((-hw, -hl), (hw, -hl), (hw, hl), (-hw, hl))  # CCW, w along (cos, sin)
    return shapely.Polygon([(b[0] + c * u - s * v, b[1] + s * u + c * v) for u, v in local])


def shapely_iou(a, b):
    """Float64 rotated 3D IoU by shapely BEV polygons x z-overlap: (N, 7) x (M, 7) -> (N, M)."""
    out = np.zeros((len(a), len(b)))
    rects_b = [_rect(y) for y in b]
    for i, x in enumerate(a):
        rx = _rect(x)
        for j, y in enumerate(b):
            dz = min(x[2] + x[5] / 2, y[2] + y[5] / 2) - max(x[2] - x[5] / 2, y[2] - y[5] / 2)
            inter = rx.intersection(rects_b[j]).area * max(dz, 0.0)
            out[i, j] = inter / (x[3] * x[4] * x[5] + y[3] * y[4] * y[5] - inter)
    return out


def hull_iou(a, b):
    """IoU of the boxes' axis-aligned hulls (what a yaw-blind evaluation would compute)."""

    def hull(x):
        c, s = np.abs(np.cos(x[:, 6:])), np.abs(np.sin(x[:, 6:]))
        extent = np.concatenate([x[:, 3:4] * c + x[:, 4:5] * s, x[:, 3:4] * s + x[:, 4:5] * c, x[:, 5:6]], 1)
        return np.concatenate([x[:, :3], extent, np.zeros((len(x), 1))], 1)

    return aligned_iou_f64(hull(np.asarray(a, np.float64)), hull(np.asarray(b, np.float64)))


@pytest.fixture(scope="module")
def yawed_scenes():
    """Two scenes of yawed GT (voxels) and jittered proposals. 600 proposals span two IoU
    blocks of the default; one scene shape keeps the explicit call to a single compile."""
    rng = np.random.default_rng(7)
    scenes = []
    for num_gt, num_pred in ((5, 600), (5, 600)):
        gt = np.concatenate(
            [
                rng.uniform(10, 150, (num_gt, 3)),
                rng.uniform(6, 30, (num_gt, 3)),
                rng.uniform(-1.5, 1.5, (num_gt, 1)),
            ],
            1,
        )
        src = gt[rng.integers(0, num_gt, num_pred)]
        pred = np.concatenate(
            [
                src[:, :3] + rng.normal(0, 2.0, (num_pred, 3)),
                src[:, 3:6] * rng.uniform(0.7, 1.3, (num_pred, 3)),
                src[:, 6:] + rng.normal(0, 0.3, (num_pred, 1)),
            ],
            1,
        )
        scenes.append((pred.astype(np.float32), rng.uniform(0, 1, num_pred), gt.astype(np.float32)))
    return [list(x) for x in zip(*scenes)]


def _assert_same_metrics(m1, m2, tol):
    assert m1.keys() == m2.keys()
    for k, v in m1.items():
        np.testing.assert_allclose(np.asarray(v, float), np.asarray(m2[k], float), atol=tol, err_msg=k)


def test_default_iou_is_rotated_iou_3d(yawed_scenes):
    default = evaluate_proposals(*yawed_scenes, top_ks=(10, 100, 2500))
    explicit = evaluate_proposals(*yawed_scenes, top_ks=(10, 100, 2500), iou_fn=rotated_iou_3d)
    _assert_same_metrics(default, explicit, tol=0.0)
    # ... which is the true rotated IoU (float64 shapely oracle) ...
    oracle = evaluate_proposals(*yawed_scenes, top_ks=(10, 100, 2500), iou_fn=shapely_iou)
    _assert_same_metrics(default, oracle, tol=1e-6)
    # ... and not a yaw-blind IoU, which would change the numbers.
    hull = evaluate_proposals(*yawed_scenes, top_ks=(10, 100, 2500), iou_fn=hull_iou)
    assert abs(hull["ar"] - default["ar"]) > 0.02 and hull["ap_50"] != default["ap_50"]
