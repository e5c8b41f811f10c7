"""The detector's quality on every kind of grid, with the threshold baseline beside it (issue 14).

    python experiments/eval_quality.py --out experiments/results/quality \
        --grids clean=runs/test_oracle --grids corrupted=runs/test_corrupt --grids nerf=runs/test_nerf \
        [--checkpoint CKPT] [--tta auto|none|flips] [--split test] [--sheet-scenes 4]

Each ``--grids KIND=ROOT`` is a dataset in the released layout whose scenes were never trained
on; all its scenes are evaluated (``--split NAME`` takes one split of ROOT's split file instead).
Both methods run through `nerfrpn_jax.detect.split_eval.evaluate_method_on_split`, which saves
every scene's proposals and ground truth (OUT/proposals/KIND/{model,threshold}/, the format of
``nerfrpn eval --save-proposals``); every number below is computed from those files, so anyone
can recompute them or add their own.

Per kind and method (boxes in voxels of each scene's grid, yaw modulo 90 degrees):

* R@0.25, R@0.5, AP@0.25, AP@0.5: the paper's protocol (`nerfrpn_jax.evaluation`), top 2500;
* ``precision_top20``: per scene, the fraction of its top 20 proposals (fewer if it has fewer)
  with IoU >= 0.25 to some GT box, averaged over scenes;
* yaw, for the GT boxes more than 10 degrees from every axis ("rotated") and the others: the
  best-IoU proposal among the top 100, its median yaw error and the fraction with IoU >= 0.5
  (recall@0.5 of the rotated boxes); also for the rotated boxes with an elongated footprint
  (long side >= 1.2 x short side, "rotated_elongated"): a round object (plant, lamp, pouf) has a
  square box whose labelled yaw nothing in the grid shows;
* ``recall_50_per_category``: the protocol's greedy matching at the top 2500, per GT category
  (scenes with label files).

Writes OUT/quality.json, OUT/quality.md (one table per metric group) and OUT/sheet.png (top-down
pictures of the first ``--sheet-scenes`` scenes of every kind, model proposals, top 20, over GT;
``--sheet-scenes 0``: no sheet).
``--rescore OUT`` recomputes quality.json and quality.md of an earlier OUT from its saved proposals.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.data import layout
from nerfrpn_jax.evaluation import blocked_rotated_iou_3d, evaluate_proposals
from nerfrpn_jax.evaluation.recall import greedy_match_ious
from nerfrpn_jax.evaluation.yaw import YAW_TOP_K, best_proposal_yaw, yaw_summary

PRECISION_TOP_K = 20
PRECISION_IOU = 0.25
PROTOCOL_TOP_K = 2500


def read_saved(folder: Path) -> list[dict]:
    """The per-scene proposals and ground truth saved by `evaluate_method_on_split`."""
    index = files.read_json(folder / "index.json", "proposals index")
    scenes = []
    for name in index["scenes"]:
        record = files.read_json(folder / name / "proposals.json", "proposals")
        z = files.read_npz(folder / name / "proposals.npz", "proposals")
        truth = record["ground_truth"]
        scenes.append({
            "name": name,
            "boxes": np.asarray(z["boxes_voxel"], np.float64).reshape(-1, 7),
            "scores": np.asarray(z["scores"], np.float64),
            "gt": np.asarray(truth["boxes_voxel"], np.float64).reshape(-1, 7),
            "gt_categories": truth["categories"],
        })
    return scenes


def precision_top(scenes: list[dict], k: int = PRECISION_TOP_K, iou: float = PRECISION_IOU) -> float:
    """Mean over scenes with proposals of the fraction of the top ``k`` proposals that hit a GT."""
    values = []
    for s in scenes:
        top = s["boxes"][:k]
        if not len(top):
            continue
        if not len(s["gt"]):
            values.append(0.0)
            continue
        values.append(float((blocked_rotated_iou_3d(top, s["gt"]).max(axis=1) >= iou).mean()))
    return float(np.mean(values)) if values else float("nan")


def yaw_rows(scenes: list[dict], k: int = YAW_TOP_K) -> np.ndarray:
    """(G, 4) `best_proposal_yaw` rows of every GT box of the scenes."""
    rows = [best_proposal_yaw(s["boxes"], s["gt"], k) for s in scenes if len(s["gt"])]
    return np.concatenate(rows) if rows else np.zeros((0, 4))


def recall_per_category(scenes: list[dict], threshold: float = 0.5, k: int = PROTOCOL_TOP_K) -> dict:
    """{category: {"num_gt", "recall"}} from the protocol's greedy matching at the top ``k``."""
    hits: dict[str, list[float]] = {}
    for s in scenes:
        if s["gt_categories"] is None or not len(s["gt"]):
            continue
        top = s["boxes"][:k]
        matched = (greedy_match_ious(blocked_rotated_iou_3d(top, s["gt"])) if len(top)
                   else np.zeros(len(s["gt"])))
        for name, value in zip(s["gt_categories"], matched):
            hits.setdefault(name, []).append(float(value >= threshold))
    return {name: {"num_gt": len(v), "recall": float(np.mean(v))} for name, v in sorted(hits.items())}


def scores_from_saved(folder: Path) -> dict:
    """Every metric of the module doc, from one saved-proposals folder."""
    scenes = read_saved(folder)
    protocol = evaluate_proposals([s["boxes"] for s in scenes], [s["scores"] for s in scenes],
                                  [s["gt"] for s in scenes], top_ks=(PROTOCOL_TOP_K,),
                                  iou_thresholds=(0.25, 0.5))
    return {
        **{k: protocol[k] for k in ("recall_25", "recall_50", "ap_25", "ap_50", "num_scenes", "num_gt")},
        "precision_top20": precision_top(scenes),
        "yaw": yaw_summary(yaw_rows(scenes)),
        "recall_50_per_category": recall_per_category(scenes),
    }


def _pct(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def _deg(v) -> str:
    return "n/a" if v is None else f"{v:.1f}"


def markdown(results: dict) -> str:
    kinds = list(results["kinds"])
    lines = [("| grid kind | method | scenes | GT | R@0.25 | R@0.5 | AP@0.25 | AP@0.5 | P@top20 | "
              "rotated GT | rotated yaw err (deg) | rotated R@0.5 | elongated rotated GT | their yaw err (deg) | "
              "axis-aligned yaw err (deg) |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind in kinds:
        for method, r in results["kinds"][kind].items():
            rot, ax, el = r["yaw"]["rotated"], r["yaw"]["axis_aligned"], r["yaw"]["rotated_elongated"]
            lines.append(f"| {kind} | {method} | {r['num_scenes']} | {r['num_gt']} | {_pct(r['recall_25'])} | "
                         f"{_pct(r['recall_50'])} | {_pct(r['ap_25'])} | {_pct(r['ap_50'])} | "
                         f"{_pct(r['precision_top20'])} | {rot['boxes']} | {_deg(rot['median_yaw_error_deg'])} | "
                         f"{_pct(rot['recall_50'])} | {el['boxes']} | {_deg(el['median_yaw_error_deg'])} | "
                         f"{_deg(ax['median_yaw_error_deg'])} |")
    categories = sorted({c for kind in kinds for c in results["kinds"][kind]["model"]["recall_50_per_category"]})
    if categories:
        lines += ["", "Model recall@0.5 per category (%), GT count in brackets:", "",
                  "| category | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
        for c in categories:
            cells = []
            for kind in kinds:
                row = results["kinds"][kind]["model"]["recall_50_per_category"].get(c)
                cells.append("-" if row is None else f"{_pct(row['recall'])} ({row['num_gt']})")
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def contact_sheet(out_png: Path, panels: list[tuple[str, Path, str]], per_row: int) -> None:
    """Top-down pictures (`nerfrpn_jax.detect.visualize.plot_top_down`) of the given scenes, tiled."""
    from PIL import Image

    from nerfrpn_jax.detect.proposals import Proposals
    from nerfrpn_jax.detect.visualize import plot_top_down

    with tempfile.TemporaryDirectory() as tmp:
        images = []
        for i, (data_root, saved, name) in enumerate(panels):
            scene = layout.load_scene(data_root, name)
            z = files.read_npz(saved / name / "proposals.npz", "proposals")
            props = Proposals(z["boxes_voxel"], z["scores"], scene.frame, "model", "")
            png = plot_top_down(Path(tmp) / f"{i}.png", scene.alpha, props, gt_boxes=scene.boxes,
                                title=f"{saved.parent.name}: {name}")
            images.append(Image.open(png).convert("RGB"))
        w = max(im.width for im in images)
        h = max(im.height for im in images)
        rows = math.ceil(len(images) / per_row)
        sheet = Image.new("RGB", (w * per_row, h * rows), "white")
        for i, im in enumerate(images):
            sheet.paste(im, ((i % per_row) * w, (i // per_row) * h))
        files.save_png(out_png, np.asarray(sheet))


def rescore(out: Path) -> int:
    """Recomputes OUT/quality.json and quality.md from OUT/proposals (same runs, new metrics)."""
    results = files.read_json(out / "quality.json", "eval_quality result")
    for kind, methods in results["kinds"].items():
        for label in methods:
            methods[label] = scores_from_saved(out / "proposals" / kind / label)
    results["definitions"] = __doc__.split("\n\n", 3)[3].strip()
    files.write_json(out / "quality.json", results)
    files.write_text(out / "quality.md", markdown(results))
    print(markdown(results))
    return 0


def _all_scenes_split(root: Path, out: Path) -> Path:
    return layout.save_split(out, [], [], layout.list_scenes(root))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grids", action="append", default=[], metavar="KIND=ROOT")
    parser.add_argument("--rescore", default=None, metavar="OUT", help="recompute an earlier OUT's numbers")
    parser.add_argument("--checkpoint", default=None, help="training workdir or step folder (default: shipped)")
    parser.add_argument("--split", default=None, help="one split of each ROOT's split file (default: all scenes)")
    parser.add_argument("--sheet-scenes", type=int, default=4, help="scenes per kind in sheet.png (0: no sheet)")
    parser.add_argument("--no-baseline", action="store_true", help="the model only (e.g. a second checkpoint)")
    parser.add_argument("--tta", choices=("auto", "none", "flips"), default="auto",
                        help="the model's test-time augmentation (auto: as its config says)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.rescore:
        return rescore(Path(args.rescore))
    if not args.grids or not args.out:
        parser.error("--grids and --out are required (or --rescore OUT)")
    if args.sheet_scenes < 0:
        parser.error(f"--sheet-scenes must be >= 0, found {args.sheet_scenes}")

    from nerfrpn_jax.detect.baseline import ThresholdMethod
    from nerfrpn_jax.detect.inference import ModelMethod
    from nerfrpn_jax.detect.split_eval import evaluate_method_on_split
    from nerfrpn_jax.train.trained_model import load_model

    kinds = {}
    for spec in args.grids:
        kind, sep, root = spec.partition("=")
        if not sep or not kind or not root:
            parser.error(f"--grids {spec!r}: expected KIND=ROOT")
        kinds[kind] = Path(root)
    out = files.check_output_dir(args.out, "--out")
    methods = {"model": ModelMethod(load_model(args.checkpoint), tta=None if args.tta == "auto" else args.tta)}
    if not args.no_baseline:
        methods["threshold"] = ThresholdMethod()
    with files.staged_dir(out) as stage:
        results = {"checkpoint": args.checkpoint or "shipped", "tta": methods["model"].tta,
                   "split": args.split or "all scenes",
                   "grids": {k: str(v) for k, v in kinds.items()}, "kinds": {},
                   "definitions": __doc__.split("\n\n", 3)[3].strip()}
        panels = []
        for kind, root in kinds.items():
            if args.split:
                split_file, split = layout.resolve_split_file(root), args.split
            else:
                split_file, split = _all_scenes_split(root, stage / "splits" / f"{kind}.npz"), "test"
            results["kinds"][kind] = {}
            for label, method in methods.items():
                saved = stage / "proposals" / kind / label
                evaluate_method_on_split(method, root, split_file, split, proposals_dir=saved)
                results["kinds"][kind][label] = scores_from_saved(saved)
            names = layout.load_split(split_file)[split][: args.sheet_scenes]
            panels += [(root, stage / "proposals" / kind / "model", n) for n in names]
        files.write_json(stage / "quality.json", results)
        files.write_text(stage / "quality.md", markdown(results))
        if panels:
            contact_sheet(stage / "sheet.png", panels, per_row=args.sheet_scenes)
    print(markdown(results))
    print(f"wrote {out}/quality.json, quality.md, {'sheet.png, ' if panels else ''}proposals/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
