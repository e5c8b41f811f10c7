"""Per-category AP, mean AP and the confusion table on hand-worked IoU matrices."""

import numpy as np
import pytest

from nerfrpn_jax.evaluation.categories import (
    category_metrics,
    confusion_matrix,
    format_confusion,
    per_category_ap,
)


def _two_scenes():
    # Scene 0: GT a (class 1), b (class 2). Scene 1: GT c (class 1), d (unlabelled, -1).
    # Detections (score, predicted class, IoU row):
    #   scene 0: d0 0.9 class 1 IoU (0.8, 0.0)   -> TP for class 1 (a)
    #            d1 0.8 class 1 IoU (0.0, 0.6)   -> class 1 has only a in scene 0: IoU 0 -> FP
    #            d2 0.4 class 2 IoU (0.1, 0.3)   -> class 2, b: 0.3 > 0.25 TP, not > 0.5
    #   scene 1: d3 0.7 class 1 IoU (0.55, 0.9)  -> class 1, c: 0.55 TP at both thresholds
    #            d4 0.6 class 2 IoU (0.0, 0.9)   -> class 2 has no GT in scene 1 -> FP
    scores = [np.array([0.9, 0.8, 0.4]), np.array([0.7, 0.6])]
    labels = [np.array([1, 1, 2]), np.array([1, 2])]
    gt_labels = [np.array([1, 2]), np.array([1, -1])]
    ious = [np.array([[0.8, 0.0], [0.0, 0.6], [0.1, 0.3]]), np.array([[0.55, 0.9], [0.0, 0.9]])]
    return scores, labels, gt_labels, ious


def test_per_category_ap_by_hand():
    aps = per_category_ap(*_two_scenes(), num_categories=3)
    # class 1 at 0.25 and 0.5: ranks d0 TP, d1 FP, d3 TP with 2 GT:
    # recall .5, .5, 1; precision 1, .5, 2/3; envelope 1, 2/3, 2/3 -> AP = .5 + .5 * 2/3
    assert aps[0.25][0] == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert aps[0.5][0] == pytest.approx(0.5 + 0.5 * 2 / 3)
    # class 2 with 1 GT: ranks d4 (0.6) FP, d2 (0.4) TP at 0.25 -> precision 1/2, AP 0.5; at 0.5 none.
    assert aps[0.25][1] == pytest.approx(0.5)
    assert aps[0.5][1] == 0.0
    # class 3 has no GT at all
    assert np.isnan(aps[0.25][2]) and np.isnan(aps[0.5][2])


def test_wrong_category_never_counts():
    # one GT of class 1 hit perfectly by a detection predicted as class 2: both classes get 0 / NaN
    aps = per_category_ap([np.array([0.9])], [np.array([2])], [np.array([1])], [np.array([[1.0]])], 2)
    assert aps[0.25][0] == 0.0 and np.isnan(aps[0.25][1])


def test_confusion_matrix_by_hand():
    scores, labels, gt_labels, ious = _two_scenes()
    table = confusion_matrix(scores, labels, gt_labels, ious, 3, t=0.25)
    # class-agnostic, pooled by score: d0 -> a (0.8); d1 -> b (0.6); d3 -> d (0.9, unlabelled,
    # not counted); d4 -> d already taken -> nothing; d2 -> argmax b (0.3) taken -> nothing.
    # So a (GT 1) matched by class 1, b (GT 2) matched by a class-1 detection, c (GT 1) missed.
    expected = np.zeros((3, 4), np.int64)
    expected[0, 0] = 1  # a
    expected[1, 0] = 1  # b confused as class 1
    expected[0, 3] = 1  # c missed
    np.testing.assert_array_equal(table, expected)


def test_category_metrics_mean_skips_classes_without_gt():
    out = category_metrics(*_two_scenes(), names=("bed", "chair", "lamp"))
    assert out["map_25"] == pytest.approx(((0.5 + 0.5 * 2 / 3) + 0.5) / 2)
    assert out["map_50"] == pytest.approx((0.5 + 0.5 * 2 / 3) / 2)
    assert out["ap_per_category"]["bed"]["num_gt"] == 2
    assert out["ap_per_category"]["lamp"]["num_gt"] == 0
    assert out["confusion"]["columns"] == ["bed", "chair", "lamp", "missed"]
    text = format_confusion(out["confusion"])
    assert "missed" in text and text.count("\n") == 4


def test_mismatched_inputs_are_named():
    with pytest.raises(ValueError, match="scene 0"):
        per_category_ap([np.array([0.9])], [np.array([1])], [np.array([1, 2])], [np.zeros((1, 1))], 2)
