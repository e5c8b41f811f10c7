"""`nerfrpn eval` and `nerfrpn detect`: the detector for users.

  nerfrpn eval --data-root DIR --split-file FILE [--split test] [--density MODE] --json OUT.json
               [--method model|threshold] [--checkpoint CKPT]
  nerfrpn detect (--features FEATURES.npz [--density MODE] | --nerf-run RUN_DIR | --ngp SNAPSHOT)
                 --out OUT_DIR [--method model|threshold] [--checkpoint CKPT] [--saliency [K]]

Without --checkpoint the model method uses the shipped model (nerfrpn_jax/assets/shipped/),
and says so clearly when none is installed. Outputs are checked before any work: `detect`
writes OUT_DIR whole (staged beside it) and refuses a non-empty OUT_DIR unless --overwrite,
which replaces it; `eval` checks that --json can be written. Heavy imports happen inside the
run functions.
"""

from __future__ import annotations

import argparse
import sys

from nerfrpn_jax import argtypes
from nerfrpn_jax.data.density import DENSITY_MODES
from nerfrpn_jax.errors import InputError, user_errors

METHODS = ("model", "threshold")


def _method_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("method")
    g.add_argument("--method", choices=METHODS, default="model",
                   help="'model': the learned detector (default); 'threshold': the classical baseline "
                        "(alpha threshold + connected components, no training)")
    g.add_argument("--checkpoint", default=None, metavar="CKPT",
                   help="training workdir (config.json + checkpoints/) or one "
                        "checkpoints/{best,latest}/<step> folder; default: the shipped model")
    g.add_argument("--stage", choices=("auto", "rpn", "rescore", "refine"), default="auto",
                   help="two-stage checkpoints: the RPN alone, or the second stage re-scoring or refining "
                        "its RoIs (auto: as the checkpoint's config says; RPN checkpoints: rpn)")
    g.add_argument("--tta", choices=("auto", "none", "flips"), default="auto",
                   help="test-time augmentation: 'flips' runs the model on the grid mirrored in x, y and both "
                        "and fuses the boxes (4x the network time); auto: as the checkpoint's config says "
                        "(the shipped model: flips)")
    g.add_argument("--input-scale", type=argtypes.float_range(0.05, 8.0), default=None, metavar="S",
                   help="resample the grid by S before the model (default: to the checkpoint's training "
                        "max-res when the longest side differs by > 5%%; 1 disables)")
    t = p.add_argument_group("threshold baseline")
    t.add_argument("--alpha-threshold", type=argtypes.unit_float, default=None,
                   help="occupied when alpha > this (default 0.3)")
    t.add_argument("--opening-radius", type=argtypes.count, default=None,
                   help="binary opening ball radius, voxels (default 0)")
    t.add_argument("--min-voxels", type=argtypes.count, default=None,
                   help="drop smaller components (default 20)")
    t.add_argument("--keep-structure", action="store_true", help="do not remove floor, ceiling and walls")


def _progress_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def register(subparsers) -> None:
    ev = subparsers.add_parser(
        "eval", help="score proposals on a dataset split (recall, AP)",
        description="Detect in every scene of a split of a dataset in the released layout and score the "
                    "proposals with the NeRF-RPN protocol: recall and AP at IoU 0.25 / 0.5, top 300 / 1000 / "
                    "2500, AR; prints the table and per-scene timing and writes the metrics as JSON.",
        epilog="example:\n  nerfrpn eval --data-root data/synth --split-file synth_split.npz --split test "
               "--json metrics.json",
    )
    ev.add_argument("--data-root", required=True, help="dataset directory (features/, obb/, ...)")
    ev.add_argument("--split-file", required=True, help="split .npz (train_scenes, val_scenes, test_scenes)")
    ev.add_argument("--split", default="test", choices=("train", "val", "test"),
                    help="which split (default test)")
    ev.add_argument("--density", default=None, choices=DENSITY_MODES,
                    help="density convention: alpha, ngp_exp (3D-FRONT), relu (ScanNet), sigma; "
                         "default as recorded")
    ev.add_argument("--json", required=True, metavar="OUT.json", help="write the metrics here")
    ev.add_argument("--max-scenes", type=argtypes.positive_int, default=None,
                    help="only the first N scenes of the split")
    ev.add_argument("--save-proposals", default=None, metavar="DIR",
                    help="also write every scene's proposals and ground truth here (a new or empty "
                         "folder, written whole), to recompute any metric later")
    _method_args(ev)
    _progress_args(ev)
    ev.set_defaults(func=run_eval)

    det = subparsers.add_parser(
        "detect", help="propose oriented 3D boxes in one grid or NeRF",
        description="Detect objects in one scene: a features .npz (released layout), a NeRF run of "
                    "`nerfrpn nerf fit` or an instant-ngp snapshot (both sampled on a grid first). Writes "
                    "OUT_DIR/proposals.json and proposals.npz (boxes in voxels and metres, with scores), "
                    "topdown.png, heatmap.png, proposals.ply and proposals.glb; ground truth, when the input "
                    "lies in a dataset, is drawn and scored.",
        epilog="examples:\n  nerfrpn detect --features data/synth/features/synth_00000.npz --out det\n"
               "  nerfrpn detect --nerf-run runs/nerf_room --out det --overwrite",
    )
    src = det.add_mutually_exclusive_group(required=True)
    src.add_argument("--features", metavar="FEATURES.npz", help="a grid in the released features layout")
    src.add_argument("--nerf-run", metavar="RUN_DIR", help="a run folder of `nerfrpn nerf fit`")
    src.add_argument("--ngp", metavar="SNAPSHOT", help="an instant-ngp snapshot (.msgpack or .ingp)")
    det.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder (new or empty)")
    det.add_argument("--overwrite", action="store_true",
                     help="replace a non-empty OUT_DIR entirely (nothing of the old content is kept)")
    det.add_argument("--density", default=None, choices=DENSITY_MODES,
                     help="density convention of --features (default: as recorded)")
    det.add_argument("--saliency", type=argtypes.positive_int, nargs="?", const=3, default=0, metavar="K",
                     help="with --nerf-run / --ngp and the model: also write saliency.npz and saliency.png, "
                          "where the top K proposals' scores are most sensitive to the density (K 3 when "
                          "the flag has no value)")
    det.add_argument("--max-res", type=argtypes.int_range(16, 1024), default=160,
                     help="sampling grid of --nerf-run / --ngp: voxels on the longest side (default 160)")
    det.add_argument("--bbox-from", default=None, metavar="FEATURES.npz",
                     help="sample --nerf-run / --ngp on this file's grid (and take its ground truth)")
    det.add_argument("--top-k", type=argtypes.count, default=20,
                     help="proposals drawn in the pictures (default 20)")
    det.add_argument("--export-top-k", type=argtypes.count, default=50,
                     help="proposals in the .ply / .glb (default 50)")
    _method_args(det)
    _progress_args(det)
    det.set_defaults(func=run_detect)


def make_method(args):
    """The detection method the arguments ask for (loads the checkpoint)."""
    from nerfrpn_jax.detect.baseline import ThresholdConfig, ThresholdMethod

    if args.method == "threshold":
        overrides = {"alpha_threshold": args.alpha_threshold, "opening_radius": args.opening_radius,
                     "min_voxels": args.min_voxels}
        config = ThresholdConfig(**{k: v for k, v in overrides.items() if v is not None},
                                 remove_structure=not args.keep_structure)
        return ThresholdMethod(config)
    from nerfrpn_jax.detect.inference import ModelMethod
    from nerfrpn_jax.train.trained_model import load_model

    return ModelMethod(load_model(args.checkpoint), input_scale=args.input_scale, stage=args.stage,
                       tta=None if args.tta == "auto" else args.tta)


def run_eval(args: argparse.Namespace) -> int:
    from nerfrpn_jax import files
    from nerfrpn_jax.detect.split_eval import evaluate_method_on_split, format_per_scene
    from nerfrpn_jax.evaluation import format_table

    files.check_output_file(args.json, "--json", suffixes=(".json",))
    if args.save_proposals is not None:
        files.check_output_dir(args.save_proposals, "--save-proposals")
    with user_errors():
        method = make_method(args)
        metrics = evaluate_method_on_split(method, args.data_root, args.split_file, args.split,
                                           density=args.density, progress=not args.quiet,
                                           max_scenes=args.max_scenes, proposals_dir=args.save_proposals)
    described = metrics["method"]
    what = described.get("checkpoint") or ", ".join(f"{k}={v}" for k, v in described.items() if k != "method")
    print(f"method {args.method} ({what}); {args.data_root}, split {args.split} "
          f"({metrics['num_scenes']} scenes), density {args.density or 'as recorded'}")
    print(format_per_scene(metrics))
    print()
    print(format_table(metrics))
    if "categories" in metrics:  # two-stage: per-category AP and the confusion table
        from nerfrpn_jax.evaluation.categories import format_confusion

        cat = metrics["categories"]
        print(f"\nper-category ({cat['num_scenes']} labelled scenes): mAP@0.25 {cat['map_25']:.3f}, "
              f"mAP@0.50 {cat['map_50']:.3f}")
        for name, row in cat["ap_per_category"].items():
            print(f"  {name:<14} GT {row['num_gt']:>4}  AP@0.25 {row['ap_25']:.3f}  AP@0.50 {row['ap_50']:.3f}")
        print(format_confusion(cat["confusion"]))
    files.write_json(args.json, metrics)
    print(f"wrote {args.json}" + (f" and the proposals under {args.save_proposals}"
                                   if args.save_proposals is not None else ""))
    return 0


def run_detect(args: argparse.Namespace) -> int:
    from nerfrpn_jax import files
    from nerfrpn_jax.detect import sources

    if args.density and not args.features:
        raise InputError("--density applies to --features only (a sampled NeRF grid is alpha)")
    if args.saliency and (args.features or args.method != "model"):
        raise InputError("--saliency needs --nerf-run or --ngp and --method model (it differentiates the "
                         "one-graph function in the field)")
    files.check_output_dir(args.out, overwrite=args.overwrite)
    with user_errors():
        method = make_method(args)
        if args.features:
            item = sources.grid_from_features(args.features, args.density)
            proposals = method.detect(item)
        else:
            if args.nerf_run:
                field = sources.field_from_run(args.nerf_run, max_res=args.max_res, bbox_from=args.bbox_from)
            else:
                field = sources.field_from_ngp(args.ngp, max_res=args.max_res, bbox_from=args.bbox_from)
            item, proposals = method.detect_field(field)
        with files.staged_dir(args.out, overwrite=args.overwrite) as staging:
            written = write_outputs(staging, item, proposals, top_k=args.top_k,
                                    export_top_k=args.export_top_k, save_grid=not args.features)
            if args.saliency:
                from nerfrpn_jax.pipeline import saliency

                result = saliency.density_saliency(field.params, method.model.variables, method.model.detector,
                                                   method.field_plan(field), top=args.saliency)
                paths = saliency.write_saliency(staging, result, title=item.name)
                written["files"].update({f"saliency_{k}": str(v) for k, v in paths.items()})
    written["files"] = {k: v.replace(str(staging), str(args.out), 1) for k, v in written["files"].items()}
    print(summary(item, proposals, written))
    return 0


def score_against_gt(item, proposals) -> dict | None:
    """`evaluate_proposals` of one scene when its ground truth is known, else None."""
    from nerfrpn_jax.evaluation import evaluate_proposals

    if item.gt_boxes is None:
        return None
    return evaluate_proposals([proposals.boxes], [proposals.scores], [item.gt_boxes])


def write_outputs(out_dir, item, proposals, *, top_k: int = 20, export_top_k: int = 50,
                  save_grid: bool = False) -> dict:
    """Writes proposals (JSON, npz), pictures and 3D files of one scene; returns
    {"files": {kind: path}, "metrics": dict or None}."""
    from pathlib import Path

    from nerfrpn_jax.detect import visualize
    from nerfrpn_jax.detect.proposals import save_proposals

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = score_against_gt(item, proposals)
    extra = {"source": item.source, "density_mode": item.density_mode,
             "num_gt": None if item.gt_boxes is None else int(len(item.gt_boxes))}
    if metrics is not None:
        extra["metrics_vs_gt"] = {k: metrics[k] for k in ("recall_25", "recall_50", "ap_25", "ap_50", "ar")}
    files = {k: str(v) for k, v in save_proposals(out, proposals, name=item.name, extra=extra).items()}
    title = f"{item.name}: {proposals.method}"
    files["topdown"] = str(visualize.plot_top_down(out / "topdown.png", item.alpha, proposals,
                                                   gt_boxes=item.gt_boxes, top_k=top_k, title=title))
    if proposals.heatmap is not None:
        files["heatmap"] = str(visualize.plot_heatmap(out / "heatmap.png", proposals.heatmap, item.grid.shape,
                                                      proposals=proposals, title=title))
    try:
        proposals.boxes_world()
        points = visualize.occupied_points(item.alpha, item.frame)
    except ValueError as e:  # x and y voxel sizes differ: no world form of yawed boxes
        print(f"note: no .ply / .glb: {e}", file=sys.stderr)
    else:
        if len(proposals):
            files["ply"] = str(visualize.export_boxes(out / "proposals.ply", proposals, top_k=export_top_k))
        if len(proposals) or len(points):
            files["glb"] = str(visualize.export_boxes(out / "proposals.glb", proposals, top_k=export_top_k,
                                                      points_world=points))
    if save_grid:
        files["features"] = save_sampled_grid(out / "sampled_features.npz", item)
    return {"files": files, "metrics": metrics}


def save_sampled_grid(path, item) -> str:
    """Writes a sampled grid as a features .npz (alpha density) so `--features` can reuse it."""
    from nerfrpn_jax.nerf.grid_export import write_features

    return str(write_features(str(path), item.grid, item.frame, "alpha", item.gt_boxes))


def summary(item, proposals, written: dict, show: int = 5) -> str:
    """Text report of one detection: what ran, the best boxes, timings, files, metrics."""
    from nerfrpn_jax.evaluation import format_table

    lines = [f"{item.name}: {proposals.method} on grid {'x'.join(map(str, item.frame.resolution))} "
             f"({item.source}); {len(proposals)} proposals, score = {proposals.score_kind}"]
    info = proposals.info
    if info.get("checkpoint"):
        lines.append(f"checkpoint {info['checkpoint']} (step {info['step']}, trained max-res "
                     f"{info['trained_max_res']}); resampled x{info['resample_scale']:.3f} to "
                     f"{'x'.join(map(str, info['resampled_shape']))}")
    try:
        world = proposals.boxes_world()
    except ValueError:
        world = None
    for i in range(min(show, len(proposals))):
        v = ", ".join(f"{x:.2f}" for x in proposals.boxes[i])
        w = "n/a" if world is None else ", ".join(f"{x:.3f}" for x in world[i])
        lines.append(f"  #{i} score {proposals.scores[i]:.4g}  voxels ({v})  metres ({w})")
    lines.append("timings: " + ", ".join(f"{k} {v:.3f} s" for k, v in proposals.timings.items()))
    if written["metrics"] is not None:
        lines.append(f"against the {len(item.gt_boxes)} ground-truth boxes:")
        lines.append(format_table(written["metrics"]))
    else:
        lines.append("no ground truth for this input (not scored)")
    lines.append("wrote " + ", ".join(written["files"].values()))
    return "\n".join(lines)
