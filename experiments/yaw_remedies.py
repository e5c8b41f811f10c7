"""The yaw remedies compared: one table from `eval_yaw.py` results of runs fine-tuned from the same model.

    python experiments/yaw_remedies.py --out experiments/results/yaw_remedies.json \
        --run "shipped::eval/shipped.json" --run "offset term::eval/B.json::nerfrpn train ..."

Each ``--run LABEL::EVAL_JSON[::COMMAND]`` names an `eval_yaw.py` output (same data root and split for
all); the optional third field records the training command. Columns: the median yaw error
(deg, modulo 90) and recall@0.5 (best IoU among the top 100) of the boxes more than 10 deg off
the axes, the median yaw error of the others, and R@0.5 / AP@0.25 / AP@0.5 over all proposals.
"""

from __future__ import annotations

import argparse
import json
import sys

from nerfrpn_jax import files


def row(label: str, result: dict, command: str | None) -> dict:
    rot, axis, overall = result["rotated"], result["axis_aligned"], result["all_proposals"]
    return {
        "remedy": label,
        "checkpoint": result["checkpoint"],
        "rotated_boxes": rot["boxes"],
        "rotated_median_yaw_error_deg": rot["median_yaw_error_deg"],
        "rotated_recall_50": rot["fraction_iou_50"],
        "axis_aligned_median_yaw_error_deg": axis["median_yaw_error_deg"],
        "recall_50": overall["recall_50"],
        "ap_25": overall["ap_25"],
        "ap_50": overall["ap_50"],
        **({"command": command} if command else {}),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, help="LABEL::EVAL_JSON[::COMMAND]")
    parser.add_argument("--out", required=True)
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    rows, sources = [], set()
    for spec in args.run:
        parts = spec.split("::", 2)
        if len(parts) < 2:
            print(f"yaw_remedies: --run {spec!r}: expected LABEL::EVAL_JSON[::COMMAND]", file=sys.stderr)
            return 2
        with open(parts[1]) as f:
            result = json.load(f)
        sources.add((result["data_root"], result["split"]))
        rows.append(row(parts[0], result, parts[2] if len(parts) > 2 else None))
    if len(sources) != 1:
        print(f"yaw_remedies: the evaluations use different data: {sorted(sources)}", file=sys.stderr)
        return 2
    (data_root, split), = sources
    files.write_json(args.out, {"data_root": data_root, "split": split, "note": args.note, "rows": rows})
    print(f"{'remedy':<44} | rot. yaw err | rot. R@0.5 | axis yaw err | R@0.5 | AP@0.25 | AP@0.5")
    for r in rows:
        print(f"{r['remedy']:<44} | {r['rotated_median_yaw_error_deg']:8.1f} deg | "
              f"{r['rotated_recall_50']:10.3f} | {r['axis_aligned_median_yaw_error_deg']:8.1f} deg | "
              f"{r['recall_50']:.3f} | {r['ap_25']:7.3f} | {r['ap_50']:.3f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
