"""Greedy Detectron-style matching: hand-worked matrices and a literal reference loop."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from nerfrpn_jax.evaluation import greedy_match_ious, recall_at


def _detectron_loop(ious):
    """The protocol read literally: min(P, G) times, mask the chosen row and column with -1."""
    ov = np.array(ious, np.float64)
    matched = np.zeros(ov.shape[1])
    for _ in range(min(ov.shape)):
        best_per_gt = ov.max(axis=0)
        gt = int(np.argmax(best_per_gt))
        row = int(np.argmax(ov[:, gt]))
        matched[gt] = ov[row, gt]
        ov[row, :] = -1.0
        ov[:, gt] = -1.0
    return matched


def test_one_proposal_best_for_two_gts_is_used_once():
    # Proposal 0 is the best for both GTs; GT 0 takes it (0.9 > 0.8), GT 1 falls back to 0.3.
    ious = [[0.9, 0.8], [0.0, 0.3]]
    np.testing.assert_array_equal(greedy_match_ious(ious), [0.9, 0.3])


def test_highest_pair_first_not_gt_order():
    # GT 1 has the highest pair (0.95 with proposal 0), so GT 0 must settle for proposal 1.
    ious = [[0.7, 0.95], [0.6, 0.1]]
    np.testing.assert_array_equal(greedy_match_ious(ious), [0.6, 0.95])


def test_fewer_proposals_than_gts_leaves_zeros():
    ious = [[0.2, 0.6, 0.4]]
    np.testing.assert_array_equal(greedy_match_ious(ious), [0.0, 0.6, 0.0])


def test_ties_go_to_lowest_index():
    # Both GTs best-match proposal 0 at 0.5: GT 0 (lowest index) takes it; GT 1 gets proposal 1.
    ious = [[0.5, 0.5], [0.1, 0.2]]
    np.testing.assert_array_equal(greedy_match_ious(ious), [0.5, 0.2])
    # Equal IoU of two proposals to one GT: the higher-ranked row is removed, so GT 1 keeps
    # its 0.4 with row 1.
    ious = [[0.5, 0.0], [0.5, 0.4]]
    np.testing.assert_array_equal(greedy_match_ious(ious), [0.5, 0.4])


def test_empty_matrices():
    assert greedy_match_ious(np.zeros((0, 3))).tolist() == [0.0, 0.0, 0.0]
    assert greedy_match_ious(np.zeros((4, 0))).shape == (0,)
    with pytest.raises(ValueError, match=r"\(P, G\)"):
        greedy_match_ious(np.zeros(3))


def test_recall_at_is_inclusive():
    assert recall_at([0.5, 0.49999999, 1.0, 0.0], 0.5) == 0.5
    assert np.isnan(recall_at([], 0.5))


@settings(max_examples=150, deadline=None)
@given(
    hnp.arrays(
        np.float64,
        hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=7),
        # few distinct values, so ties are frequent
        elements=st.sampled_from([0.0, 0.1, 0.25, 0.5, 0.75, 1.0]),
    )
)
def test_incremental_matching_equals_literal_loop(ious):
    np.testing.assert_array_equal(greedy_match_ious(ious), _detectron_loop(ious))
