"""Scores that rank (issue 14): the NMS IoU and the pre-NMS top-k, swept on a validation split.

    python experiments/score_nms_study.py --data-root ROOT [--split val] [--checkpoint CKPT] \
        [--nms 0.1,0.2,0.3,0.4,0.5] [--pre-nms-top-k 300,1000] --out experiments/results/score_nms.json

For every (NMS IoU, pre-NMS top-k) pair the model (default: the shipped one) runs on every scene
of the split with that post-processing (`nerfrpn_jax.models.postprocess`; FCOS score
``sqrt(sigmoid(cls) * sigmoid(centerness))``) and the proposals are scored as in
`eval_quality.py`: R@0.25, R@0.5, AP@0.25, AP@0.5 (the protocol, top 2500), the precision of
the top 20 per scene (IoU >= 0.25 to some GT) and the rotated boxes' median yaw error. Prints a
table and writes the JSON (one row per setting, the command and the checkpoint).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

from eval_quality import scores_from_saved

from nerfrpn_jax import files
from nerfrpn_jax.data import layout


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-root", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--checkpoint", default=None, help="training workdir or step folder (default: shipped)")
    parser.add_argument("--nms", type=_floats, default=[0.1, 0.2, 0.3, 0.4, 0.5])
    parser.add_argument("--pre-nms-top-k", type=lambda t: [int(v) for v in _floats(t)], default=[300])
    parser.add_argument("--out", required=True, help="JSON file")
    args = parser.parse_args(argv)

    from nerfrpn_jax.detect.inference import ModelMethod
    from nerfrpn_jax.detect.split_eval import evaluate_method_on_split
    from nerfrpn_jax.train.trained_model import load_model

    out = files.check_output_file(args.out, "--out", (".json",))
    split_file = layout.resolve_split_file(args.data_root)
    model = load_model(args.checkpoint)
    base = model.detector.config
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for top_k in args.pre_nms_top_k:
            for nms in args.nms:
                config = dataclasses.replace(base, nms_iou=nms, pre_nms_top_k=top_k)
                method = ModelMethod(dataclasses.replace(model, detector=model.detector.clone(config=config)))
                saved = Path(tmp) / f"k{top_k}_nms{nms}"
                evaluate_method_on_split(method, args.data_root, split_file, args.split, proposals_dir=saved,
                                         progress=False)
                s = scores_from_saved(saved)
                rows.append({"nms_iou": nms, "pre_nms_top_k": top_k,
                             **{k: s[k] for k in ("recall_25", "recall_50", "ap_25", "ap_50", "precision_top20",
                                                  "num_scenes", "num_gt")},
                             "rotated_median_yaw_error_deg": s["yaw"]["rotated"]["median_yaw_error_deg"]})
                r = rows[-1]
                print(f"pre-NMS top {top_k:5d}  NMS {nms:.2f}: R25 {100 * r['recall_25']:.1f}  R50 "
                      f"{100 * r['recall_50']:.1f}  AP25 {100 * r['ap_25']:.1f}  AP50 {100 * r['ap_50']:.1f}  "
                      f"P@20 {100 * r['precision_top20']:.1f}", flush=True)
    files.write_json(out, {"checkpoint": args.checkpoint or "shipped", "data_root": args.data_root,
                           "split": args.split, "trained_nms_iou": base.nms_iou,
                           "trained_pre_nms_top_k": base.pre_nms_top_k,
                           "command": "python experiments/score_nms_study.py " + " ".join(sys.argv[1:]),
                           "rows": rows})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
