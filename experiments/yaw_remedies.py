"""The yaw remedies compared: one table from `eval_quality.py` results of runs fine-tuned from the same model.

    python experiments/yaw_remedies.py --out experiments/results/yaw_remedies.json --kind corrupted \
        --run "shipped::q/shipped/quality.json" --run "offset term::q/B/quality.json::nerfrpn train ..."

Each ``--run LABEL::QUALITY_JSON[::COMMAND]`` names an `eval_quality.py` output (the same grids and
split for all); the optional third field records the training command; ``--kind`` picks the grid
kind. Columns (the model's rows): the median yaw error (deg, modulo 90) and recall@0.5 (best IoU
among the top 100) of the boxes more than 10 deg off the axes, the median yaw error of the
others, the rotated boxes' with an elongated footprint, and R@0.5 / AP@0.25 / AP@0.5 / precision
in the top 20 over all proposals.
"""

from __future__ import annotations

import argparse
import sys

from nerfrpn_jax import files


def row(label: str, result: dict, kind: str, command: str | None) -> dict:
    model = result["kinds"][kind]["model"]
    rot, axis, elongated = (model["yaw"][k] for k in ("rotated", "axis_aligned", "rotated_elongated"))
    return {
        "remedy": label,
        "checkpoint": result["checkpoint"],
        "rotated_boxes": rot["boxes"],
        "rotated_median_yaw_error_deg": rot["median_yaw_error_deg"],
        "rotated_recall_50": rot["recall_50"],
        "rotated_elongated_boxes": elongated["boxes"],
        "rotated_elongated_median_yaw_error_deg": elongated["median_yaw_error_deg"],
        "axis_aligned_median_yaw_error_deg": axis["median_yaw_error_deg"],
        "recall_50": model["recall_50"],
        "ap_25": model["ap_25"],
        "ap_50": model["ap_50"],
        "precision_top20": model["precision_top20"],
        **({"command": command} if command else {}),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, help="LABEL::EVAL_JSON[::COMMAND]")
    parser.add_argument("--out", required=True)
    parser.add_argument("--kind", required=True, help="the grid kind of the eval_quality results")
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    rows, sources = [], set()
    for spec in args.run:
        parts = spec.split("::", 2)
        if len(parts) < 2:
            print(f"yaw_remedies: --run {spec!r}: expected LABEL::QUALITY_JSON[::COMMAND]", file=sys.stderr)
            return 2
        result = files.read_json(parts[1], "eval_quality result")
        if args.kind not in result["kinds"]:
            print(f"yaw_remedies: {parts[1]} has no grid kind {args.kind!r} ({sorted(result['kinds'])})",
                  file=sys.stderr)
            return 2
        sources.add((result["grids"][args.kind], result["split"]))
        rows.append(row(parts[0], result, args.kind, parts[2] if len(parts) > 2 else None))
    if len(sources) != 1:
        print(f"yaw_remedies: the evaluations use different data: {sorted(sources)}", file=sys.stderr)
        return 2
    (data_root, split), = sources
    files.write_json(args.out, {"data_root": data_root, "kind": args.kind, "split": split, "note": args.note,
                                "rows": rows})
    print(f"{'remedy':<44} | rot. yaw err | rot. R@0.5 | axis yaw err | R@0.5 | AP@0.25 | AP@0.5 | P@20")
    for r in rows:
        print(f"{r['remedy']:<44} | {r['rotated_median_yaw_error_deg']:8.1f} deg | "
              f"{r['rotated_recall_50']:10.3f} | {r['axis_aligned_median_yaw_error_deg']:8.1f} deg | "
              f"{r['recall_50']:.3f} | {r['ap_25']:7.3f} | {r['ap_50']:.3f} | {r['precision_top20']:.3f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
