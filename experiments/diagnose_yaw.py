"""Why the IoU loss does not teach the yaw: measurements behind `losses.fcos_loss`'s offset term.

    python experiments/diagnose_yaw.py --data-root runs/synth360 --split-file runs/synth360/synth_split.npz \
        [--checkpoint WORKDIR] [--scenes 12] [--out experiments/results/diagnose_yaw.json]

1. Loss landscape (no data): a rotated target box (voxels, one FCOS location at its centre,
   stride 1) and a prediction with the target's hull and midpoint offsets (alpha, beta). For each
   target (w, l, yaw) it records the loss and its gradient w.r.t. the offsets at both axis-aligned
   corners (0.5, -0.5) and (-0.5, 0.5), and where 2000 steps of gradient descent on the offsets
   (lr 0.01) from each corner end: the yaw error (deg, modulo 90) of the decoded box, with the
   IoU loss alone (offset_weight 0) and with the offset term (offset_weight 1).
2. The model (default: the shipped one) on the first ``--scenes`` test rooms (turned by
   ``--rotate-deg`` first, boxes exactly, when given): the correlation of its raw offsets with
   their targets and the median yaw error at the positives; its raw offsets at
   the FCOS positives against their targets, split into axis-aligned and rotated GTs (yaw more
   than 10 deg from the axes): which corner the predictions sit next to, which corner's side the
   targets lie on, the yaw error of the boxes decoded at the positives, and that error by
   footprint aspect (min(w, l) / max(w, l)).
3. Per object (same rooms): the median yaw of the boxes decoded at its positives, its error
   against the object's own yaw and against the room's axes (the grid's axes turned by
   ``--rotate-deg``), for the objects that stand off the room's axes (> 10 deg: what
   ``--yaw-mix free`` / ``scattered`` stands freely) and those along them. A detector that reads
   the yaw off the walls puts the first group near the room's axes, not near their own yaw.
   ``--split all`` takes every scene of the split file (e.g. a validation root made for this).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.data import augment, batching, layout
from nerfrpn_jax.evaluation.yaw import ELONGATED, ROTATED_DEG, axis_distance_deg
from nerfrpn_jax.train.trained_model import load_model
from nerfrpn_jax.models import detector as dt
from nerfrpn_jax.models import fcos_head, fcos_targets, losses

CORNER_A, CORNER_B = (0.5, -0.5), (-0.5, 0.5)
QUARTER = math.pi / 2


def yaw_error_deg(a, b):
    return np.degrees(np.abs((np.asarray(a) - np.asarray(b) + QUARTER / 2) % QUARTER - QUARTER / 2))


def one_location_targets(gt_box):
    gt = jnp.asarray([gt_box], jnp.float32)
    t = fcos_targets.assign_locations(gt[:, :3], jnp.ones(1), jnp.asarray([[-1.0, math.inf]]),
                                      jnp.ones(1, bool), gt, jnp.ones(1, bool))
    return {k: v[None] for k, v in t.items()}


def offset_loss(offsets, targets, offset_weight):
    box = targets["box"].at[..., 6:].set(offsets)
    return losses.fcos_loss(jnp.zeros((1, 1)), box, jnp.zeros((1, 1)), jnp.ones((1, 1), bool), targets,
                            offset_weight=offset_weight)[0]


def landscape() -> list[dict]:
    vg = jax.jit(jax.value_and_grad(offset_loss))
    rows = []
    for w, l in ((4.0, 2.0), (3.0, 2.5), (2.0, 2.0), (6.0, 1.0)):
        for yaw_deg in (15, 30, 45, 60, 75, -30):
            gt_box = np.array([16.0, 16.0, 8.0, w, l, 6.0, math.radians(yaw_deg)])
            targets = one_location_targets(gt_box)
            row = {"w": w, "l": l, "yaw_deg": yaw_deg,
                   "target_offsets": np.asarray(targets["box"][0, 0, 6:]).round(4).tolist()}
            for name, corner in (("A", CORNER_A), ("B", CORNER_B)):
                value, grad = vg(jnp.asarray(corner), targets, 0.0)
                row[f"iou_loss_at_{name}"] = float(value)
                row[f"iou_grad_at_{name}"] = np.asarray(grad).round(4).tolist()
                for weight in (0.0, 1.0):
                    offsets = jnp.asarray(corner, jnp.float32)
                    for _ in range(2000):
                        offsets = offsets - 0.01 * vg(offsets, targets, weight)[1]
                    box = targets["box"][0, 0].at[6:].set(jnp.clip(offsets, -0.5, 0.5))
                    theta = float(fcos_head.decode_boxes(box, jnp.asarray(gt_box[:3]), 1.0)[6])
                    key = f"descent_from_{name}_weight{weight:g}_yaw_err_deg"
                    row[key] = float(yaw_error_deg(theta, gt_box[6]))
            rows.append(row)
    return rows


def model_offsets(data_root, split_file, checkpoint, num_scenes, rotate_deg: float = 0.0,
                  split_name: str = "test") -> dict:
    model = load_model(checkpoint)
    det = model.detector
    apply = jax.jit(lambda v, g: det.apply(v, g, False))
    rows, objects = [], []
    split = layout.load_split(split_file)
    names = sorted(n for part in split.values() for n in part) if split_name == "all" else split[split_name]
    for name in names[:num_scenes]:
        batch = batching.pad_batch([layout.load_scene(data_root, name)], square_xy=True)
        grid, boxes, box_mask = batch.grid, batch.boxes, batch.box_mask
        off_room_axes = axis_distance_deg(np.asarray(boxes[0])[:, 6]) > ROTATED_DEG
        if rotate_deg:
            # the grid turned exactly (trilinear), its boxes with it; boxes leaving it are dropped
            g, b = augment.rotate_scale(grid[0], boxes[0], box_mask[0], math.radians(rotate_deg), 1.0)
            b = np.asarray(b)
            keep = np.asarray(box_mask[0]) & (b[:, :2] > 0).all(1) & (b[:, :2] < np.asarray(g.shape[:2])).all(1)
            grid, boxes, box_mask = np.asarray(g)[None], b[None], keep[None]
        out = apply(model.variables, jnp.asarray(grid))
        shapes, masks = dt._level_geometry(det, out, jnp.asarray(batch.mask))
        locs, strides, ranges = fcos_targets.pyramid_locations(shapes, det.strides, det.config.size_ranges)
        valid = fcos_head.flatten_valid(masks)
        t = fcos_targets.fcos_targets(locs, strides, ranges, valid, boxes, box_mask)
        _, box, _ = fcos_head.flatten_outputs(out)
        pos = np.asarray(t["labels"][0] & valid[0])
        gt = np.asarray(boxes[0])[np.asarray(t["matched"][0])[pos]]
        decoded = np.asarray(fcos_head.decode_boxes(box[0][pos], locs[pos], strides[pos]))
        aspect = np.minimum(gt[:, 3], gt[:, 4]) / np.maximum(gt[:, 3], gt[:, 4])
        rows.append(np.column_stack([
            yaw_error_deg(gt[:, 6], 0.0), np.asarray(box[0])[pos, 6:], np.asarray(t["box"][0])[pos, 6:],
            yaw_error_deg(decoded[:, 6], gt[:, 6]), aspect]))
        matched = np.asarray(t["matched"][0])[pos]
        for j in np.unique(matched):
            sel, b = matched == j, np.asarray(boxes[0])[j]
            objects.append((off_room_axes[j], np.median(yaw_error_deg(decoded[sel, 6], b[6])),
                            np.median(yaw_error_deg(decoded[sel, 6], math.radians(rotate_deg))),
                            max(b[3], b[4]) / max(min(b[3], b[4]), 1e-9)))
    r = np.concatenate(rows)
    near_a_pred = np.abs(r[:, 1:3] - CORNER_A).sum(1) < np.abs(r[:, 1:3] - CORNER_B).sum(1)
    near_a_tgt = np.abs(r[:, 3:5] - CORNER_A).sum(1) < np.abs(r[:, 3:5] - CORNER_B).sum(1)
    out = {"checkpoint": checkpoint or "shipped", "scenes": min(num_scenes, len(names)), "split": split_name,
           "rotate_deg": rotate_deg,
           "offset_correlation_alpha_beta": [float(np.corrcoef(r[:, 1 + i], r[:, 3 + i])[0, 1]) for i in (0, 1)],
           "median_yaw_err_deg_at_positives": float(np.median(r[:, 5]))}
    for name, sel in (("axis_aligned", r[:, 0] <= 10), ("rotated", r[:, 0] > 10)):
        x = r[sel]
        out[name] = {
            "positives": int(sel.sum()),
            "pred_offsets_mean": x[:, 1:3].mean(0).round(4).tolist(),
            "target_offsets_mean": x[:, 3:5].mean(0).round(4).tolist(),
            "pred_nearer_corner_A": float(near_a_pred[sel].mean()),
            "target_nearer_corner_A": float(near_a_tgt[sel].mean()),
            "pred_on_target_side": float((near_a_pred == near_a_tgt)[sel].mean()),
            "median_yaw_err_deg_at_positives": float(np.median(x[:, 5])),
            "median_yaw_err_deg_by_aspect": {
                f"[{lo}, {hi})": (float(np.median(x[(x[:, 6] >= lo) & (x[:, 6] < hi), 5]))
                                  if ((x[:, 6] >= lo) & (x[:, 6] < hi)).any() else None)
                for lo, hi in ((0.0, 0.6), (0.6, 0.85), (0.85, 1.01))},
            "fraction_aspect_over_0.85": float((x[:, 6] >= 0.85).mean()),
        }
    o = np.asarray(objects, np.float64).reshape(-1, 4)
    out["per_object"] = {}
    for name, sel in (("off_room_axes", o[:, 0] > 0), ("along_room_axes", o[:, 0] == 0)):
        x = o[sel]
        long = x[:, 3] >= ELONGATED
        out["per_object"][name] = {
            "objects": int(sel.sum()),
            "median_yaw_err_deg_vs_own_yaw": float(np.median(x[:, 1])) if len(x) else None,
            "median_yaw_err_deg_vs_room_axes": float(np.median(x[:, 2])) if len(x) else None,
            "elongated_objects": int(long.sum()),
            "elongated_median_yaw_err_deg_vs_own_yaw": float(np.median(x[long, 1])) if long.any() else None,
            "elongated_median_yaw_err_deg_vs_room_axes": float(np.median(x[long, 2])) if long.any() else None,
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-root", required=True)
    parser.add_argument("--split-file", required=True)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--split", default="test", choices=("train", "val", "test", "all"),
                        help="the split file's part the rooms come from (all: every scene)")
    parser.add_argument("--rotate-deg", type=float, default=0.0,
                        help="turn every test grid (and its boxes) by this angle first (part 2)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                      "diagnose_yaw.json"))
    args = parser.parse_args(argv)
    rows = landscape()
    print(f"{'w x l':>9} {'yaw':>4} | descent from A, B: IoU alone (deg) | with offset term (deg)")
    for r in rows:
        err = [r[f"descent_from_{c}_weight{w}_yaw_err_deg"] for w in (0, 1) for c in "AB"]
        print(f"{r['w']:>4.0f} x {r['l']:<3.0f} {r['yaw_deg']:>4d} | {err[0]:6.1f} {err[1]:6.1f} | "
              f"{err[2]:6.1f} {err[3]:6.1f}")
    model = model_offsets(args.data_root, args.split_file, args.checkpoint, args.scenes, args.rotate_deg, args.split)
    print("offset correlation (alpha, beta):", model["offset_correlation_alpha_beta"],
          "median yaw error at positives:", model["median_yaw_err_deg_at_positives"])
    for name in ("axis_aligned", "rotated"):
        print(name, model[name])
    for name, row in model["per_object"].items():
        print(name, row)
    files.write_json(args.out, {"landscape": rows, "model": model})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
