"""VOC all-points AP: curves worked out by hand."""

import numpy as np
import pytest

from nerfrpn_jax.evaluation import (
    average_precision_from_hits,
    pooled_average_precision,
    voc_average_precision,
)


def test_envelope_on_five_detections():
    # Hits in rank order: FP, TP, FP, TP, TP with 3 GT boxes.
    # recall    = 0, 1/3, 1/3, 2/3, 1
    # precision = 0, 1/2, 1/3, 1/2, 3/5
    # envelope from the right = 3/5 everywhere, so AP = 3 * (1/3) * 3/5 = 0.6
    # (without the envelope: (1/2 + 1/2 + 3/5) / 3 = 0.5333).
    recall = [0.0, 1 / 3, 1 / 3, 2 / 3, 1.0]
    precision = [0.0, 1 / 2, 1 / 3, 1 / 2, 3 / 5]
    assert voc_average_precision(recall, precision) == pytest.approx(0.6, abs=1e-12)
    assert average_precision_from_hits([0, 1, 0, 1, 1], num_gt=3) == pytest.approx(0.6, abs=1e-12)


def test_envelope_with_recall_below_one():
    # TP, FP, TP, FP, TP with 4 GT: recall .25, .25, .5, .5, .75; precision 1, 1/2, 2/3, 1/2, 3/5;
    # envelope 1, 2/3, 2/3, 3/5, 3/5 -> AP = .25 * 1 + .25 * 2/3 + .25 * 3/5 = 0.5666...
    assert average_precision_from_hits([1, 0, 1, 0, 1], num_gt=4) == pytest.approx(
        0.25 + 0.25 * 2 / 3 + 0.25 * 0.6, abs=1e-12
    )


def test_degenerate_curves():
    assert average_precision_from_hits([], num_gt=2) == 0.0
    assert average_precision_from_hits([0, 0], num_gt=2) == 0.0
    assert average_precision_from_hits([1, 1], num_gt=2) == 1.0
    assert np.isnan(average_precision_from_hits([0, 0], num_gt=0))
    with pytest.raises(ValueError, match=r"\(D,\)"):
        voc_average_precision([0.5], [1.0, 0.5])


def test_pooled_detection_taking_a_used_gt_is_false_positive():
    # One scene, 2 GT. Det 0 (score .9) IoU (1.0, 0.0); det 1 (score .8) IoU (0.5, 0.4):
    # det 1's argmax GT (0) is taken, so it is a FP although GT 1 (0.4 > 0.25) is free.
    # Hits TP, FP -> recall .5, .5; precision 1, .5 -> AP = 0.5.
    ious = [np.array([[1.0, 0.0], [0.5, 0.4]])]
    aps = pooled_average_precision([np.array([0.9, 0.8])], ious, [0.25])
    assert aps[0.25] == 0.5


def test_pooled_strict_threshold_and_zero_gt_scene():
    # Scene 0 has no GT (its detection is a FP); scene 1's detection has IoU exactly 0.5.
    scores = [np.array([0.9]), np.array([0.7])]
    ious = [np.zeros((1, 0)), np.array([[0.5]])]
    aps = pooled_average_precision(scores, ious, [0.25, 0.5])
    assert aps[0.25] == 0.5  # FP, TP: recall 0, 1; precision 0, 1/2
    assert aps[0.5] == 0.0  # 0.5 is not > 0.5
