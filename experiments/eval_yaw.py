"""Yaw errors of a detector: for every ground-truth box, the proposal (of the top 100) with the
highest rotated 3D IoU, its yaw error and IoU, split into axis-aligned and rotated boxes; and the
split's recall / AP at IoU 0.25 and 0.5 over all proposals (`nerfrpn_jax.evaluation`).

    python experiments/eval_yaw.py --data-root runs/synth360 --split-file runs/synth360/synth_split.npz \
        [--split test] [--checkpoint WORKDIR] [--out experiments/results/eval_yaw.json]

A box counts as rotated when its yaw is more than 10 degrees from every axis. The yaw error is
taken modulo pi/2 (a box equals itself turned by pi/2 with w and l swapped), in [0, 45] degrees;
``fraction_iou_50`` of the rotated boxes is their recall@0.5 among the top 100.
Without --checkpoint the shipped model is evaluated.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.boxes import rotated_iou_3d
from nerfrpn_jax.data import layout
from nerfrpn_jax.detect import inference
from nerfrpn_jax.detect.sources import GridInput
from nerfrpn_jax.evaluation.metrics import evaluate_proposals
from nerfrpn_jax.train.trained_model import load_model

ROTATED_DEG = 10.0
TOP_K = 100


def axis_distance_deg(theta) -> np.ndarray:
    """Degrees from the nearest axis direction, in [0, 45]."""
    quarter = math.pi / 2
    return np.degrees(np.abs((np.asarray(theta) + quarter / 2) % quarter - quarter / 2))


def match_yaw(gt: np.ndarray, proposals: np.ndarray) -> np.ndarray:
    """(N, 3) per GT box: yaw error (deg, modulo 90), best IoU, GT distance from the axes (deg)."""
    if not len(proposals):
        return np.column_stack([np.full(len(gt), np.nan), np.zeros(len(gt)), axis_distance_deg(gt[:, 6])])
    iou = np.asarray(rotated_iou_3d(gt.astype(np.float64), proposals.astype(np.float64)))
    best = iou.argmax(axis=1)
    error = axis_distance_deg(proposals[best, 6] - gt[:, 6])
    return np.column_stack([error, iou[np.arange(len(gt)), best], axis_distance_deg(gt[:, 6])])


def summarize(rows: np.ndarray) -> dict:
    out = {}
    for name, mask in (("axis_aligned", rows[:, 2] <= ROTATED_DEG), ("rotated", rows[:, 2] > ROTATED_DEG)):
        sel = rows[mask]
        out[name] = {
            "boxes": int(mask.sum()),
            "median_yaw_error_deg": float(np.nanmedian(sel[:, 0])) if len(sel) else None,
            "mean_best_iou": float(sel[:, 1].mean()) if len(sel) else None,
            "fraction_iou_50": float((sel[:, 1] >= 0.5).mean()) if len(sel) else None,
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-root", required=True)
    parser.add_argument("--split-file", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default=None, help="training workdir or step folder (default: shipped)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "eval_yaw.json"))
    args = parser.parse_args(argv)

    method = inference.ModelMethod(load_model(args.checkpoint))
    rows, pred_boxes, pred_scores, gt_boxes = [], [], [], []
    for name in layout.load_split(args.split_file)[args.split]:
        scene = layout.load_scene(args.data_root, name)
        props = method.detect(GridInput(name, scene.grid(), scene.frame, scene.density_mode, scene.boxes))
        pred_boxes.append(props.boxes)
        pred_scores.append(props.scores)
        gt_boxes.append(scene.boxes)
        if len(scene.boxes):
            rows.append(match_yaw(scene.boxes, props.boxes[:TOP_K]))
    summary = summarize(np.concatenate(rows))
    top_k = max(1, max(len(b) for b in pred_boxes))
    metrics = evaluate_proposals(pred_boxes, pred_scores, gt_boxes, top_ks=(top_k,),
                                 iou_thresholds=(0.25, 0.5))
    overall = {k: metrics[k] for k in ("recall_25", "recall_50", "ap_25", "ap_50", "num_scenes", "num_gt")}
    result = {"data_root": args.data_root, "split": args.split, "checkpoint": args.checkpoint or "shipped",
              "rotated_threshold_deg": ROTATED_DEG, "top_k": TOP_K, **summary, "all_proposals": overall}
    files.write_json(args.out, result)
    print(f"{'boxes':<14} | {'n':>4} | {'median yaw err':>14} | {'mean IoU':>8} | {'IoU >= 0.5':>10}")
    for name in ("axis_aligned", "rotated"):
        s = summary[name]
        if s["boxes"]:
            print(f"{name:<14} | {s['boxes']:>4} | {s['median_yaw_error_deg']:>11.1f} deg | "
                  f"{s['mean_best_iou']:>8.3f} | {s['fraction_iou_50']:>10.2f}")
    print(f"all boxes: R@0.25 {overall['recall_25']:.3f}, R@0.5 {overall['recall_50']:.3f}, "
          f"AP@0.25 {overall['ap_25']:.3f}, AP@0.5 {overall['ap_50']:.3f} ({overall['num_gt']} boxes)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
