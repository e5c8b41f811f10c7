"""`nerfrpn eval`: a detection method evaluated on one split of a dataset, scored by the
paper's protocol (`nerfrpn_jax.evaluation.evaluate_proposals`).

Every scene of the split is loaded with `nerfrpn_jax.data.layout.load_scene` (any
directory in the released layout, boxes in voxels), detected by a method
(`nerfrpn_jax.detect.inference.ModelMethod` or `nerfrpn_jax.detect.baseline.ThresholdMethod`),
and the per-scene proposals and GT boxes go to `evaluate_proposals` in voxels of each
scene's own grid (the model's boxes are mapped back from its voxel scale first).

The result is the dict of `evaluate_proposals` (recall_25, recall_50, ap_25, ap_50, ar,
recall_NN_topK, ...) with these keys added: ``method`` (what ran and its options),
``data_root``, ``split_file``, ``split``, ``density``, ``per_scene`` (name, resolution, GT
and proposal counts, recall at each threshold, seconds per stage) and ``timing`` (mean
and median seconds per scene over the stages, compile time apart).

With ``proposals_dir`` every scene's proposals are also written, so that any metric can be
recomputed without rerunning the method: ``DIR/<scene>/proposals.{json,npz}`` in the format of
`nerfrpn detect` (`nerfrpn_jax.detect.proposals.save_proposals`; boxes in voxels of the scene's
grid), the JSON with the scene's ``ground_truth`` (``boxes_voxel`` (M, 7) and ``categories``,
null without label files), and ``DIR/index.json`` (data root, split, method, scene names). The
folder is written whole when the evaluation ends, or not at all.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np

from nerfrpn_jax.evaluation import (
    PAPER_IOU_THRESHOLDS,
    PAPER_TOP_KS,
    evaluate_proposals,
    threshold_tag,
)


def _run_seconds(timings: dict) -> float:
    """Seconds of a scene's stages, compilation left out."""
    return float(sum(v for k, v in timings.items() if not k.endswith("_compile")))


def evaluate_method_on_split(
    method,
    data_root,
    split_file,
    split: str = "test",
    *,
    density: str | None = None,
    top_ks=PAPER_TOP_KS,
    iou_thresholds=PAPER_IOU_THRESHOLDS,
    progress: bool = True,
    max_scenes: int | None = None,
    proposals_dir=None,
) -> dict:
    """Detects and scores every scene of a split (module doc).

    Args:
      method: an object with ``detect(GridInput) -> Proposals`` and ``describe()``.
      data_root: dataset directory (features/, obb/, ...).
      split_file: the split .npz.
      split: "train", "val" or "test".
      density: density convention (None: as recorded in each file).
      top_ks, iou_thresholds: passed to `evaluate_proposals`.
      progress: tqdm bar.
      max_scenes: evaluate only the first N scenes of the split (None: all).
      proposals_dir: a new or empty folder for the per-scene proposals (module doc), or None.

    Raises:
      ValueError: an unknown split, an empty split, or a scene that cannot be loaded (the
        message names it).
    """
    from nerfrpn_jax import files
    from nerfrpn_jax.data.layout import SPLITS, load_split

    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, found {split!r}")
    names = load_split(split_file)[split]
    if max_scenes is not None:
        names = names[: int(max_scenes)]
    if not names:
        raise ValueError(f"{split_file}: split {split!r} lists no scenes")
    staged = (files.staged_dir(proposals_dir, option="--save-proposals") if proposals_dir is not None
              else contextlib.nullcontext())
    with staged as out_dir:
        metrics = _evaluate(method, data_root, names, density, top_ks, iou_thresholds, progress, split,
                            out_dir)
        metrics.update(data_root=str(data_root), split_file=str(split_file), split=split, density=density)
        if out_dir is not None:
            files.write_json(out_dir / "index.json", {
                "data_root": str(data_root), "split_file": str(split_file), "split": split,
                "density": density, "method": metrics["method"], "scenes": list(names),
                "files": "<scene>/proposals.json and proposals.npz (nerfrpn_jax.detect.proposals); "
                         "boxes in voxels of each scene's grid; ground truth in the JSON"})
    return metrics


def _evaluate(method, data_root, names, density, top_ks, iou_thresholds, progress, split, out_dir) -> dict:
    from tqdm import tqdm

    from nerfrpn_jax.data.layout import load_scene
    from nerfrpn_jax.detect.proposals import save_proposals
    from nerfrpn_jax.detect.sources import GridInput

    vocabulary = tuple(getattr(method, "categories", ()) or ())
    ids = {name: i + 1 for i, name in enumerate(vocabulary)}
    pred_boxes, pred_scores, gt_boxes, per_scene = [], [], [], []
    labelled = []  # (scores, predicted ids, GT ids, boxes, GT boxes) of scenes with labels
    bar = tqdm(names, desc=f"eval {split}", unit="scene", disable=not progress, dynamic_ncols=True)
    for name in bar:
        t0 = time.perf_counter()
        scene = load_scene(data_root, name, density=density)
        load_s = time.perf_counter() - t0
        item = GridInput(scene.name, scene.grid(), scene.frame, scene.density_mode, scene.boxes,
                         str(Path(data_root) / "features" / f"{name}.npz"))
        proposals = method.detect(item)
        if vocabulary and proposals.categories is not None and scene.categories is not None:
            unknown = sorted(set(scene.categories) - set(ids))
            if unknown:
                raise ValueError(f"scene {name}: categories {unknown} are not in the model's vocabulary "
                                 f"{list(vocabulary)}")
            labelled.append((proposals.scores, np.array([ids[c] for c in proposals.categories], np.int64),
                             np.array([ids[c] for c in scene.categories], np.int64), proposals.boxes,
                             scene.boxes))
        if out_dir is not None:
            truth = {"boxes_voxel": scene.boxes.tolist(),
                     "categories": None if scene.categories is None else list(scene.categories)}
            save_proposals(out_dir / name, proposals, name=name, extra={"ground_truth": truth})
        pred_boxes.append(proposals.boxes)
        pred_scores.append(proposals.scores)
        gt_boxes.append(scene.boxes)
        per_scene.append({
            "name": name,
            "resolution": list(scene.resolution),
            "num_gt": len(scene.boxes),
            "num_proposals": len(proposals),
            "load_s": load_s,
            "timings_s": dict(proposals.timings),
            "seconds": _run_seconds(proposals.timings),
        })
        bar.set_postfix(proposals=len(proposals), s=f"{per_scene[-1]['seconds']:.2f}")

    metrics = evaluate_proposals(pred_boxes, pred_scores, gt_boxes, top_ks=top_ks,
                                 iou_thresholds=iou_thresholds)
    for t in metrics["iou_thresholds"]:
        tag = threshold_tag(t)
        for row, value in zip(per_scene, metrics[f"per_scene_recall_{tag}"]):
            row[f"recall_{tag}"] = value
    if labelled:
        metrics["categories"] = _category_metrics(labelled, vocabulary, metrics["iou_thresholds"])
    seconds = np.array([row["seconds"] for row in per_scene])
    compile_s = sum(v for row in per_scene for k, v in row["timings_s"].items() if k.endswith("_compile"))
    stages = sorted({k for row in per_scene for k in row["timings_s"] if not k.endswith("_compile")})
    metrics.update(
        method=method.describe(),
        per_scene=per_scene,
        timing={
            "mean_s_per_scene": float(seconds.mean()),
            "median_s_per_scene": float(np.median(seconds)),
            "compile_s_total": float(compile_s),
            "per_stage_mean_s": {
                s: float(np.mean([row["timings_s"].get(s, 0.0) for row in per_scene])) for s in stages},
            "note": "seconds per scene exclude loading and compilation (compiled once per grid shape)",
        },
    )
    return metrics


def _category_metrics(labelled, vocabulary, thresholds) -> dict:
    from nerfrpn_jax.evaluation import blocked_rotated_iou_3d
    from nerfrpn_jax.evaluation.categories import category_metrics

    ious = [blocked_rotated_iou_3d(b, g) if len(b) and len(g) else np.zeros((len(b), len(g)))
            for _, _, _, b, g in labelled]
    out = category_metrics([s for s, *_ in labelled], [p for _, p, *_ in labelled],
                           [g for _, _, g, *_ in labelled], ious, vocabulary, thresholds=thresholds)
    out["num_scenes"] = len(labelled)
    return out


def format_per_scene(metrics: dict) -> str:
    """A text table of the per-scene rows of `evaluate_method_on_split`."""
    tags = [threshold_tag(t) for t in metrics["iou_thresholds"]]
    header = ["scene", "grid", "GT", "proposals", *(f"R@{int(t) / 100:.2f}" for t in tags), "seconds"]
    rows = []
    for row in metrics["per_scene"]:
        recalls = ["n/a" if row[f"recall_{t}"] is None or np.isnan(row[f"recall_{t}"]) else
                   f"{100 * row[f'recall_{t}']:.1f}%" for t in tags]
        rows.append([row["name"], "x".join(map(str, row["resolution"])), str(row["num_gt"]),
                     str(row["num_proposals"]), *recalls, f"{row['seconds']:.3f}"])
    widths = [max(len(r[c]) for r in [header, *rows]) for c in range(len(header))]
    def fmt(r):
        return "  ".join([r[0].ljust(widths[0]), *(v.rjust(w) for v, w in zip(r[1:], widths[1:]))])

    timing = metrics["timing"]
    stages = ", ".join(f"{k} {v:.3f}" for k, v in timing["per_stage_mean_s"].items())
    footer = (f"mean {timing['mean_s_per_scene']:.3f} s / scene (median {timing['median_s_per_scene']:.3f}; "
              f"per stage: {stages}); compilation {timing['compile_s_total']:.1f} s in total, not included")
    return "\n".join([fmt(header), *(fmt(r) for r in rows), footer])
