"""format_table: the paper's figures as text."""

import numpy as np
import pytest

from nerfrpn_jax.evaluation import evaluate_proposals, format_table


def _iou_x(a, b):
    """IoU of boxes that differ only along x (theta = 0, same y/z extents)."""
    lo = np.maximum(a[:, None, 0] - a[:, None, 3] / 2, b[None, :, 0] - b[None, :, 3] / 2)
    hi = np.minimum(a[:, None, 0] + a[:, None, 3] / 2, b[None, :, 0] + b[None, :, 3] / 2)
    inter = np.clip(hi - lo, 0, None)
    return inter / (a[:, None, 3] + b[None, :, 3] - inter)


def _unit(x):
    return [x + 0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 0.0]


def test_table_rows_and_values():
    # 4 GT at x = 0, 10, 20, 30. Ranked proposals: exact hit on GT 0, then 2 misses, then an
    # exact hit on GT 1. Top 1: recall 1/4; top 4: 2/4. AP: TP, FP, FP, TP -> .25 * 1 + .25 * .5.
    gts = np.array([_unit(x) for x in (0, 10, 20, 30)])
    pred = np.array([_unit(0), _unit(50), _unit(60), _unit(10)])
    m = evaluate_proposals([pred], [np.array([0.9, 0.8, 0.7, 0.6])], [gts], top_ks=(1, 4), iou_fn=_iou_x)
    lines = format_table(m).splitlines()
    assert lines[0].split() == ["IoU", "0.25", "IoU", "0.50", "AR"]
    assert lines[2].split() == ["Recall,", "top", "1", "25.0%", "25.0%", "25.0%"]
    assert lines[3].split() == ["Recall,", "top", "4", "50.0%", "50.0%", "50.0%"]
    assert lines[4].split() == ["AP,", "top", "4", "37.5%", "37.5%"]
    text = "\n".join(lines)
    assert "1 scenes, 4 GT boxes, 4 proposals evaluated, 0 scenes without proposals" in text
    assert "0.25, 0.30, ..., 0.95" in text


def test_table_prints_nan_as_na_and_rejects_foreign_dicts():
    m = evaluate_proposals([np.zeros((0, 7))], [np.zeros(0)], [np.zeros((0, 7))], iou_fn=_iou_x)
    assert "n/a" in format_table(m) and "nan" not in format_table(m)
    with pytest.raises(ValueError, match="lacks key 'top_ks'"):
        format_table({"recall_25": 0.5})
