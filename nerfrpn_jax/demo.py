"""`make demo` / `nerfrpn demo` / ``python -m nerfrpn_jax.demo --out demo_out``: the whole
pipeline on one procedural room, on a CPU, in minutes.

1. ``synth``: a furnished room (`nerfrpn_jax.data.synth`): its oracle grid and boxes in
   the released layout, and posed RGB-D renders;
2. ``nerf fit``: the JAX hash-grid NeRF fitted to the renders (`nerfrpn_jax.nerf.fit`);
3. ``nerf sample``: the NeRF sampled voxel for voxel on the oracle grid (so the
   generator's boxes are its ground truth), written as a dataset scene;
4. ``detect``: the threshold baseline on the oracle grid and on the NeRF grid, and the
   shipped learned detector (or ``--checkpoint``) on both; when no model is installed
   this is said plainly and nothing stands in for it;
5. recall and AP of every run against the generator's boxes (`evaluate_proposals`),
   pictures (top-down view with proposals and ground truth, heat map), .ply/.glb files
   and ``demo_summary.json`` (what ran, with sizes, seeds and timings).

``--quick`` shrinks every stage (a 32-voxel grid, a few tiny views, a short fit) for
tests; its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
from pathlib import Path

SCENE = "synth_00000"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo (`full` and `quick` presets).

    Attributes:
      max_res: voxels on the room grid's longest side.
      views_general, views_per_object, image_size: the synthetic capture.
      nerf_steps, nerf_batch_rays, nerf_samples_per_ray: the NeRF fit.
    """

    max_res: int = 64
    views_general: int = 80
    views_per_object: int = 2
    image_size: int = 96
    nerf_steps: int = 700
    nerf_batch_rays: int = 2048
    nerf_samples_per_ray: int | None = None


FULL = DemoConfig()
QUICK = DemoConfig(max_res=32, views_general=8, views_per_object=0, image_size=24, nerf_steps=8,
                   nerf_batch_rays=128, nerf_samples_per_ray=8)


class _Stages:
    """Prints numbered stage headers with elapsed times and records them."""

    def __init__(self, total: int):
        self.total, self.index, self.start = total, 0, time.perf_counter()
        self.records: list[dict] = []
        self._t = None

    def begin(self, title: str) -> None:
        self.index += 1
        self._t = time.perf_counter()
        print(f"\n[{self.index}/{self.total}] {title}  (t = {self._t - self.start:.0f} s)", flush=True)
        self.records.append({"stage": title})

    def end(self, **facts) -> None:
        seconds = time.perf_counter() - self._t
        self.records[-1].update(seconds=round(seconds, 2), **facts)
        print(f"      done in {seconds:.1f} s", flush=True)


def _args(argv=None, prog: str = "python -m nerfrpn_jax.demo") -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return parser.parse_args(argv)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    parser.add_argument("--seed", type=int, default=0, help="room seed (default 0)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes for tests (numbers mean nothing)")
    parser.add_argument("--nerf-steps", type=int, default=None,
                        help="NeRF training steps (default 700; quick 8)")
    parser.add_argument("--max-res", type=int, default=None,
                        help="grid voxels on the longest side (default 64)")
    parser.add_argument("--checkpoint", default=None, help="detector workdir instead of the shipped model")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="run the whole pipeline on one synthetic room (make demo)",
        description="Generate a room, fit a NeRF to its renders, sample the grid, detect with the threshold "
                    "baseline and the shipped model, and score both against the generator's boxes.",
    )
    add_arguments(parser)
    parser.set_defaults(func=run)


def _config(args) -> DemoConfig:
    config = QUICK if args.quick else FULL
    overrides = {"nerf_steps": args.nerf_steps, "max_res": args.max_res}
    return dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})


def _metrics_row(metrics: dict) -> dict:
    return {k: metrics[k] for k in ("recall_25", "recall_50", "ap_25", "ap_50", "ar", "num_gt")}


def run(args: argparse.Namespace) -> int:
    """Runs the demo (module doc); returns the exit status."""
    from nerfrpn_jax.data.layout import load_scene, save_scene
    from nerfrpn_jax.data.synth.generate import SynthConfig, generate_dataset
    from nerfrpn_jax.data.synth.transforms import ViewConfig
    from nerfrpn_jax.detect import sources
    from nerfrpn_jax.detect.baseline import ThresholdMethod
    from nerfrpn_jax.detect.cli import write_outputs
    from nerfrpn_jax.detect.inference import ModelMethod
    from nerfrpn_jax.train.checkpoint import CheckpointError
    from nerfrpn_jax.train.trained_model import ShippedModelMissing, load_model
    from nerfrpn_jax import files
    from nerfrpn_jax.nerf import fit as nerf_fit
    from nerfrpn_jax.nerf import fit_config as nerf_fit_config

    config = _config(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.quiet
    stages = _Stages(5)
    print(f"nerfrpn-jax demo{' (--quick: tiny sizes, numbers mean nothing)' if args.quick else ''}: "
          f"one procedural room, seed {args.seed}, grid {config.max_res} voxels on the longest side, "
          f"output in {out}/")

    # 1. the room
    stages.begin("synth: generate a furnished room (oracle grid, boxes, posed RGB-D renders)")
    data_dir = out / "data"
    views = ViewConfig(general=config.views_general, per_object=config.views_per_object,
                       size=config.image_size)
    meta = generate_dataset(data_dir, SynthConfig(num_scenes=1, seed=args.seed, max_res=config.max_res,
                                                  images=True, views=views), progress=progress)
    oracle = load_scene(data_dir, SCENE)
    stage = meta["scenes"][0]
    print(f"      {stage['room_type']} room {stage['room_size']} m, {len(oracle.boxes)} objects "
          f"({', '.join(oracle.categories or [])}), grid {'x'.join(map(str, oracle.resolution))}, "
          f"{stage.get('n_views', 0)} views of {config.image_size} px")
    stages.end(room_type=stage["room_type"], num_objects=len(oracle.boxes),
               resolution=list(oracle.resolution), num_views=stage.get("n_views", 0))

    # 2. the NeRF
    stages.begin(f"nerf fit: JAX hash-grid NeRF, {config.nerf_steps} steps x {config.nerf_batch_rays} rays")
    run_dir = out / "nerf_run"
    train_config = dataclasses.replace(nerf_fit_config.TrainConfig(), steps=config.nerf_steps,
                                       batch_rays=config.nerf_batch_rays, seed=args.seed)
    render_config = nerf_fit_config.DEFAULT_RENDER
    if config.nerf_samples_per_ray:
        render_config = dataclasses.replace(render_config, n_samples=config.nerf_samples_per_ray)
    with files.staged_dir(run_dir, overwrite=True) as staging:  # a rerun replaces the last run whole
        nerf_metrics = nerf_fit.fit(str(data_dir / "nerf" / SCENE), str(staging), train_config,
                                    render_config=render_config, progress=progress)
    print(f"      held-out PSNR {nerf_metrics['psnr_test']:.2f} dB ({nerf_metrics['eval_split']} views), "
          f"{nerf_metrics['rays_per_second']:.0f} rays/s")
    stages.end(psnr_test=nerf_metrics["psnr_test"], rays_per_second=nerf_metrics["rays_per_second"])

    # 3. the NeRF's grid, aligned with the oracle grid
    stages.begin("nerf sample: the NeRF on the oracle grid, voxel for voxel (alpha = 1 - exp(-sigma * 0.01))")
    field = sources.field_from_run(run_dir, bbox_from=data_dir / "features" / f"{SCENE}.npz")
    nerf_item = sources.sample_field(field)
    nerf_root = out / "nerf_grid"
    save_scene(nerf_root, SCENE, nerf_item.grid, field.frame.bbox_min, field.frame.bbox_max, oracle.boxes,
               density="alpha", categories=oracle.categories)
    occupied = float((nerf_item.alpha > 0.5).mean())
    print(f"      wrote {nerf_root}/features/{SCENE}.npz; occupied (alpha > 0.5): NeRF {occupied:.3f}, "
          f"oracle {float((oracle.alpha > 0.5).mean()):.3f}")
    stages.end(occupied_fraction_nerf=occupied)

    # 4. detection
    stages.begin("detect: threshold baseline and learned detector, on the oracle and the NeRF grid")
    oracle_item = sources.GridInput(SCENE, oracle.grid(), oracle.frame, oracle.density_mode, oracle.boxes,
                                    f"oracle grid {data_dir}/features/{SCENE}.npz")
    nerf_item.source = f"NeRF grid {nerf_root}/features/{SCENE}.npz"
    methods = [("threshold", ThresholdMethod())]
    model_note = None
    try:
        model = load_model(args.checkpoint)
        methods.append(("model", ModelMethod(model)))
        model_note = (f"learned detector: {'shipped model' if model.shipped else 'checkpoint'} {model.path} "
                      f"(step {model.step}, {model.config.model.head} on {model.config.model.backbone}, "
                      f"trained max-res {model.trained_max_res})")
    except ShippedModelMissing as e:
        model_note = f"learned detector: NOT RUN. {e}"
    except CheckpointError as e:
        model_note = f"learned detector: NOT RUN, the checkpoint is unusable: {e}"
    print(f"      {model_note}")
    results = []
    for method_name, method in methods:
        for grid_name, item in (("oracle", oracle_item), ("nerf", nerf_item)):
            proposals = method.detect(item)
            folder = out / f"{method_name}_{grid_name}"
            written = write_outputs(folder, item, proposals)
            compile_s = sum(v for k, v in proposals.timings.items() if k.endswith("_compile"))
            row = {"method": method_name, "grid": grid_name, "num_proposals": len(proposals),
                   "seconds": round(sum(proposals.timings.values()) - compile_s, 3),
                   "compile_seconds": round(compile_s, 1),
                   **_metrics_row(written["metrics"]), "folder": str(folder)}
            results.append(row)
            print(f"      {method_name:9s} on {grid_name:6s}: {len(proposals):4d} proposals, recall@0.25 "
                  f"{100 * row['recall_25']:.1f}%, recall@0.5 {100 * row['recall_50']:.1f}% -> {folder}/")
    stages.end(runs=len(results))

    # 5. summary
    stages.begin("summary")
    table = _table(results, len(oracle.boxes))
    print(table)
    stages.end()
    summary = {
        "what_ran": {
            "python": sys.version.split()[0], "platform": platform.platform(), "quick": bool(args.quick),
            "seed": args.seed, "config": dataclasses.asdict(config), "scene": SCENE,
            "learned_detector": model_note,
        },
        "stages": stages.records,
        "results": results,
        "nerf": {k: nerf_metrics[k]
                 for k in ("psnr_test", "eval_split", "steps", "train_seconds", "rays_per_second")},
        "total_seconds": round(time.perf_counter() - stages.start, 1),
    }
    files.write_json(out / "demo_summary.json", summary)
    tmp = out / ".demo_summary.txt.tmp"
    tmp.write_text(table + "\n")
    tmp.replace(out / "demo_summary.txt")
    print(f"\nwrote {out}/demo_summary.json; pictures in {out}/*/topdown.png and heatmap.png, "
          f"3D boxes in {out}/*/proposals.glb; total {time.perf_counter() - stages.start:.0f} s")
    print(model_note)
    return 0


def _table(results: list[dict], num_gt: int) -> str:
    header = f"{'method':10s} {'grid':7s} {'proposals':>9s} {'R@0.25':>7s} {'R@0.50':>7s} {'AP@0.25':>8s} " \
             f"{'AP@0.50':>8s} {'s/scene':>8s}"
    lines = [f"recall and AP against the generator's {num_gt} boxes (top 2500 proposals; rotated 3D IoU)",
             header, "-" * len(header)]
    for r in results:
        lines.append(f"{r['method']:10s} {r['grid']:7s} {r['num_proposals']:9d} {100 * r['recall_25']:6.1f}% "
                     f"{100 * r['recall_50']:6.1f}% {100 * r['ap_25']:7.1f}% {100 * r['ap_50']:7.1f}% "
                     f"{r['seconds']:8.3f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    return run(_args(argv))


if __name__ == "__main__":
    sys.exit(main())
