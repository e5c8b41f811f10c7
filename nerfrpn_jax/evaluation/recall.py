"""Detectron-style proposal recall: greedy one-to-one matching of proposals to GT boxes.

The NeRF-RPN protocol (reference notes, section 7) matches the top-K proposals of one scene
to its GT boxes greedily, ``min(P, G)`` times: take the GT whose best remaining proposal has
the highest IoU, record that IoU for the GT, then remove that proposal and that GT. GTs left
unmatched record 0. Recall at a threshold t is the fraction of GTs whose recorded IoU is
``>= t`` (inclusive, unlike the strict ``>`` of AP).

Ties are broken by the lowest index: among GTs with equal best IoU the first GT wins, and
among proposals with equal IoU to the chosen GT the first proposal (the higher-ranked one,
since rows are in descending score order) is removed.
"""

from __future__ import annotations

import numpy as np


def greedy_match_ious(ious) -> np.ndarray:
    """Greedy one-to-one matching; the IoU each GT box gets.

    Args:
      ious: (P, G) IoU of P proposals (rows, in rank order) against G GT boxes (columns).

    Returns:
      (G,) float64: the IoU recorded for each GT by the greedy matching, 0 for GTs left
      unmatched (when P < G).
    """
    work = np.array(ious, dtype=np.float64, copy=True)
    if work.ndim != 2:
        raise ValueError(f"greedy_match_ious: expected a (P, G) matrix, found shape {work.shape}")
    num_props, num_gt = work.shape
    matched = np.zeros(num_gt, np.float64)
    if num_props == 0 or num_gt == 0:
        return matched
    cols = np.arange(num_gt)
    # Best remaining proposal of every remaining GT; kept up to date incrementally: removing a
    # proposal only changes the columns whose best it was.
    best_row = np.argmax(work, axis=0)
    best_val = work[best_row, cols]
    for _ in range(min(num_props, num_gt)):
        gt = int(np.argmax(best_val))
        row = int(best_row[gt])
        matched[gt] = best_val[gt]
        best_val[gt] = -np.inf
        work[row, :] = -np.inf
        stale = np.flatnonzero((best_row == row) & np.isfinite(best_val))
        if stale.size:
            best_row[stale] = np.argmax(work[:, stale], axis=0)
            best_val[stale] = work[best_row[stale], stale]
    return matched


def recall_at(matched_ious, threshold: float) -> float:
    """Fraction of GTs whose matched IoU is ``>= threshold``; NaN when there is no GT.

    Args:
      matched_ious: (G,) IoU per GT, as returned by `greedy_match_ious` (pooled over scenes).
      threshold: IoU threshold in (0, 1].
    """
    matched_ious = np.asarray(matched_ious, np.float64)
    if matched_ious.size == 0:
        return float("nan")
    return float(np.count_nonzero(matched_ious >= threshold) / matched_ious.size)
