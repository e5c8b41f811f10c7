"""Yaw accuracy of proposals: hand-worked cases."""

import math

import numpy as np
import pytest

from nerfrpn_jax.evaluation.yaw import axis_distance_deg, best_proposal_yaw, yaw_summary

RAD = math.radians


def test_axis_distance_is_modulo_90_degrees():
    np.testing.assert_allclose(axis_distance_deg(np.radians([0, 10, 44, 46, 90, -30, 135, -95])),
                               [0, 10, 44, 44, 0, 30, 45, 5], atol=1e-9)


def test_best_proposal_among_the_top_k():
    gt = np.array([[10, 10, 5, 4, 2, 2, RAD(30)],    # rotated, elongated (aspect 2)
                   [30, 30, 5, 3, 3, 2, 0.0]])         # axis-aligned square
    props = np.array([[10, 10, 5, 4, 2, 2, 0.0],        # axis-aligned on the rotated GT
                      [10, 10, 5, 4, 2, 2, RAD(28)],    # 2 degrees off: the better IoU
                      [30, 30, 5, 3, 3, 2, RAD(91)]])   # 1 degree off the square (modulo 90)
    rows = best_proposal_yaw(props, gt)
    np.testing.assert_allclose(rows[:, 0], [2.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(rows[:, 2:], [[30.0, 2.0], [0.0, 1.0]], atol=1e-6)
    assert rows[0, 1] > 0.9 and rows[1, 1] > 0.9
    # only the first proposal ranked: the rotated GT's best is the axis-aligned box
    first = best_proposal_yaw(props, gt, top_k=1)
    assert first[0, 0] == pytest.approx(30.0, abs=1e-6) and first[0, 1] < 0.75
    assert first[1, 1] == 0.0  # no overlap with the square

    summary = yaw_summary(rows)
    assert summary["rotated"]["boxes"] == summary["rotated_elongated"]["boxes"] == 1
    assert summary["rotated"]["median_yaw_error_deg"] == pytest.approx(2.0, abs=1e-6)
    assert summary["rotated"]["recall_50"] == 1.0
    assert summary["axis_aligned"]["boxes"] == 1
    assert summary["axis_aligned"]["median_yaw_error_deg"] == pytest.approx(1.0, abs=1e-6)


def test_no_proposals_and_no_ground_truth():
    gt = np.array([[1, 1, 1, 2, 1, 1, RAD(20)]])
    rows = best_proposal_yaw(np.zeros((0, 7)), gt)
    assert np.isnan(rows[0, 0]) and rows[0, 1] == 0.0
    assert best_proposal_yaw(np.zeros((3, 7)), np.zeros((0, 7))).shape == (0, 4)
    empty = yaw_summary(np.zeros((0, 4)))
    assert empty["rotated"] == {"boxes": 0, "median_yaw_error_deg": None, "mean_best_iou": None, "recall_50": None}
