"""RPN alone vs RPN + stage 2 (objectness re-scoring only, and with box refinement), on test sets.

    python experiments/rcnn_comparison.py --checkpoint WORKDIR \
        --set corrupt=/tmp/rcnn/test_corrupt --set oracle=/tmp/rcnn/test_oracle \
        [--max-scenes N] [--out experiments/results/rcnn_comparison.json]

WORKDIR is a two-stage training run (configs/synth_rcnn_tiny.py). Every scene of each set (all
of its splits: the sets are generated for testing only) goes once through
`two_stage.stage_outputs` (the RPN, its RoIs after the RoI NMS, RoI align, the second-stage
head); from that one forward pass the variants are:

* ``rpn``: the RPN's own post-processing of the same outputs (the RPN-only path of `nerfrpn
  detect --stage rpn`; with the RPN frozen these are the shipped RPN's proposals);
* ``rescore``: the RoIs scored by the second stage's object probability, then the paper's test
  time (score >= 0.5, NMS 0.1); ``rescore_all``: the same without the 0.5 threshold;
* ``refine`` / ``refine_all``: the refined RoIs (paper eq. 7 deltas), with / without the threshold.

Metrics: `evaluate_proposals` (recall and VOC AP at IoU 0.25 / 0.5, class-agnostic) and, for the
second-stage variants, `evaluation.categories.category_metrics` (per-category AP, mAP, the
confusion table). Grids must be at the model's training voxel scale (no resampling here).
Prints a table and writes the JSON with the commands and the paper's objectness numbers.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.data import layout
from nerfrpn_jax.data.batching import pad_batch
from nerfrpn_jax.evaluation import blocked_rotated_iou_3d, evaluate_proposals
from nerfrpn_jax.evaluation.categories import category_metrics
from nerfrpn_jax.models import two_stage
from nerfrpn_jax.models.detector import proposals_from_outputs
from nerfrpn_jax.train.trained_model import load_model

VARIANTS = ("rpn", "rescore", "rescore_all", "refine", "refine_all")
# Paper supplement, objectness classification on 3D-FRONT (anchor-free VGG19 RPN): the second
# stage did not raise AP; the RPN figures of the main table (reference notes section 10).
PAPER = {"note": "paper supplement: adding the objectness classifier did not improve AP over the RPN; "
                 "RPN (anchor-free VGG19, 3D-FRONT): AP25 85.2, AP50 59.9 (%)",
         "rpn_ap_25": 0.852, "rpn_ap_50": 0.599}


def _compiled(model):
    def forward(variables, grid, mask, sizes):
        batch = {"grid": grid, "mask": mask, "sizes": sizes}
        stages = {False: two_stage.stage_outputs(model, variables, batch, refine_steps=1)}
        stages[True] = stages[False] if model.second.refine_steps == 1 else two_stage.stage_outputs(
            model, variables, batch)
        rpn = proposals_from_outputs(model.rpn, stages[False]["rpn_outputs"], mask, sizes)
        out = {"rpn": rpn}
        for name, refine, threshold in (("rescore", False, None), ("rescore_all", False, 0.0),
                                        ("refine", True, None), ("refine_all", True, 0.0)):
            out[name] = two_stage.detections(model, stages[refine], refine=refine, score_threshold=threshold)
        return out

    return jax.jit(forward)


def evaluate_set(loaded, root, *, max_scenes=None) -> dict:
    model = loaded.detector
    vocabulary = tuple(model.second.categories)
    ids = {c: i + 1 for i, c in enumerate(vocabulary)}
    split = layout.load_split(layout.resolve_split_file(root, ""))
    names = [n for s in layout.SPLITS for n in split[s]][:max_scenes]
    fn = _compiled(model)
    floor = -(-loaded.trained_max_res // 32) * 32
    per = {v: {"boxes": [], "scores": [], "labels": []} for v in VARIANTS}
    gts, gt_labels, seconds = [], [], []
    for name in names:
        scene = layout.load_scene(root, name)
        if max(scene.resolution) != loaded.trained_max_res:
            raise ValueError(f"{root}/{name}: grid {scene.resolution}, the model was trained at max-res "
                             f"{loaded.trained_max_res}")
        shape = tuple(max(-(-n // 32) * 32, floor) for n in scene.resolution)
        batch = pad_batch([(scene.grid(), np.zeros((0, 7), np.float32))], buckets=[shape])
        sizes = jnp.asarray(scene.resolution, jnp.float32)[None]
        t0 = time.perf_counter()
        out = jax.device_get(fn(loaded.variables, batch.grid, batch.mask, sizes))
        seconds.append(time.perf_counter() - t0)
        for v in VARIANTS:
            keep = np.asarray(out[v]["valid"][0], bool)
            scores = np.asarray(out[v]["scores"][0])[keep]
            order = np.argsort(-scores, kind="stable")
            per[v]["boxes"].append(np.asarray(out[v]["boxes"][0], np.float64)[keep][order])
            per[v]["scores"].append(scores[order].astype(np.float64))
            if v != "rpn":
                per[v]["labels"].append(np.asarray(out[v]["categories"][0])[keep][order])
        gts.append(np.asarray(scene.boxes, np.float64))
        gt_labels.append(np.array([ids.get(c, -1) for c in (scene.categories or [])] or
                                  [-1] * len(scene.boxes), np.int64))
    result = {"root": str(root), "num_scenes": len(names), "num_boxes": int(sum(len(g) for g in gts)),
              "seconds_per_scene_median": float(np.median(seconds[1:] or seconds))}
    for v in VARIANTS:
        m = evaluate_proposals(per[v]["boxes"], per[v]["scores"], gts, top_ks=(300,),
                               iou_thresholds=(0.25, 0.5))
        row = {k: m[k] for k in ("recall_25", "recall_50", "ap_25", "ap_50")}
        row["boxes_per_scene"] = float(np.mean([len(s) for s in per[v]["scores"]]))
        if v != "rpn":
            ious = [blocked_rotated_iou_3d(b, g) if len(b) and len(g) else np.zeros((len(b), len(g)))
                    for b, g in zip(per[v]["boxes"], gts)]
            cat = category_metrics(per[v]["scores"], per[v]["labels"], gt_labels, ious, vocabulary)
            row["map_25"], row["map_50"] = cat["map_25"], cat["map_50"]
            row["categories"] = cat
        result[v] = row
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="two-stage training workdir or step folder")
    p.add_argument("--set", action="append", required=True, metavar="NAME=DIR", help="a test set")
    p.add_argument("--max-scenes", type=int, default=None)
    p.add_argument("--out", default="experiments/results/rcnn_comparison.json")
    args = p.parse_args(argv)
    loaded = load_model(args.checkpoint)
    if loaded.categories is None:
        print(f"{args.checkpoint} is not a two-stage checkpoint", file=sys.stderr)
        return 2
    record = {"command": "python " + " ".join(sys.argv), "checkpoint": loaded.describe(), "paper": PAPER,
              "sets": {}}
    print(f"{'set':<10}{'variant':<13}{'R@.25':>7}{'R@.5':>7}{'AP@.25':>8}{'AP@.5':>7}{'mAP@.25':>9}"
          f"{'mAP@.5':>8}{'boxes':>7}")
    for spec in args.set:
        name, _, root = spec.partition("=")
        res = evaluate_set(loaded, root, max_scenes=args.max_scenes)
        record["sets"][name] = res
        for v in VARIANTS:
            r = res[v]
            cats = f"{r['map_25']:>9.3f}{r['map_50']:>8.3f}" if "map_25" in r else f"{'':>17}"
            print(f"{name:<10}{v:<13}{r['recall_25']:>7.3f}{r['recall_50']:>7.3f}{r['ap_25']:>8.3f}"
                  f"{r['ap_50']:>7.3f}{cats}{r['boxes_per_scene']:>7.1f}")
        files.write_json(args.out, record)  # after each set: partial results survive
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
