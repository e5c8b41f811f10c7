"""Benchmark of the NeRF side: fit quality on a generated room, and throughput with and
without empty-space skipping, measured in the same run.

Steps (all on the CPU, in this process):

1. Generate one room with posed images: ``nerfrpn data synth --out OUT --num-scenes 1
   --seed S --max-res R --images`` (skipped when --scene-dir points at an existing one).
2. Fit with the default settings: ``nerfrpn nerf fit --data OUT/nerf/<scene> --out RUN``
   (held-out PSNR from metrics.json).
3. Sample the fitted field on the oracle's grid: ``nerfrpn nerf sample --run RUN --out
   RUN/features/<scene>.npz --bbox-from OUT/features/<scene>.npz``; occupancy IoU of
   alpha > 0.5 against the oracle's alpha > 0.5.
4. With the fitted field and its occupancy grid, time (interleaved, median of repeats after
   warm-up) a train step and a render pass with skipping (the defaults: 16 samples per ray
   in occupied, visible space in training, 32 in rendering) and with plain stratified
   sampling (64 samples per ray, no skipping) on the same ray batches; and the sampling of a
   160^3-class grid. Rays per second count every ray of a batch; "trained" rays per second
   only those that entered the loss (all, unless a sample budget is configured).

Writes a table to stdout and experiments/results/bench_nerf.json. Timings on a shared
machine are noisy: the load average at the start and end is recorded with them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

from nerfrpn_jax import cli, files
from nerfrpn_jax.data import layout
from nerfrpn_jax.nerf import rays, render, run_folder, sampler, step, views
from nerfrpn_jax.nerf.ray_pool import RayPool

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_nerf.json")
PLAIN = render.RenderConfig(n_samples=64, skip_empty=False, sample_budget=0)


def _median_time(fn, repeats: int) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)


def measure_training(run, scene, repeats: int, batch_rays: int) -> dict:
    """Train-step rays/s and samples/s, skipping vs plain, same batches and start state."""
    pool = RayPool(scene.train, run.train_config.background, 1, run.train_config.random_background_for_hits)
    batches = [pool.batch(batch_rays) for _ in range(repeats + 1)]
    out = {}
    configs = {"skip": run.train_render_config, "plain": PLAIN}
    states = {}
    for name, rc in configs.items():
        opt_state = step.make_optimizer(run.train_config).init(run.params)
        states[name] = step.TrainState(jax.numpy.asarray(0), run.params, opt_state)
    samples = {name: [] for name in configs}
    times = {name: [] for name in configs}
    for i, batch in enumerate(batches):
        for name, rc in configs.items():  # interleaved: both see the same machine load
            state = jax.tree_util.tree_map(lambda x: jax.numpy.array(x, copy=True), states[name])
            start = time.perf_counter()
            new_state, stats = step.train_step(
                state, run.grid, batch, jax.random.PRNGKey(i),
                field_config=run.field_config, render_config=rc, config=run.train_config,
            )
            jax.block_until_ready(new_state)
            elapsed = time.perf_counter() - start
            if i > 0:  # the first call compiles
                times[name].append(elapsed)
                samples[name].append((int(stats["samples"]), int(stats["evaluated"]), float(stats["complete"])))
    for name, rc in configs.items():
        t = statistics.median(times[name])
        valid, evaluated, complete = (float(np.mean(v)) for v in zip(*samples[name]))
        out[name] = {
            "seconds_per_step": t,
            "rays_per_s": batch_rays / t,
            # rays that entered the loss (the sample budget leaves the others out)
            "trained_rays_per_s": batch_rays * complete / t,
            "samples_per_s": evaluated / t,
            "evaluated_samples_per_ray": evaluated / batch_rays,
            "valid_samples_per_ray": valid / batch_rays,
            "complete_ray_fraction": complete,
            "slots_per_ray": rc.n_samples,
            "min_seconds_per_step": min(times[name]),
        }
    out["speedup_rays_per_s"] = out["skip"]["rays_per_s"] / out["plain"]["rays_per_s"]
    out["speedup_trained_rays_per_s"] = out["skip"]["trained_rays_per_s"] / out["plain"]["trained_rays_per_s"]
    return out


def measure_rendering(run, scene, repeats: int, chunk: int = 8192) -> dict:
    """Forward-only rendering rays/s of held-out views, skipping vs plain."""
    cams = scene.test.cameras if len(scene.test.cameras) else scene.train.cameras
    o, d = rays.camera_rays(cams, 0)
    o, d = o.reshape(-1, 3)[:chunk], d.reshape(-1, 3)[:chunk]
    batch = {"origins": o, "directions": d, "background": np.zeros((len(o), 3), np.float32)}
    out = {}
    for name, rc in {"skip": run.render_config, "plain": PLAIN}.items():
        def fn():
            return views.render_batch(
                run.params, run.grid, batch, field_config=run.field_config, render_config=rc
            )

        jax.block_until_ready(fn())
        t, tmin = _median_time(fn, repeats)
        out[name] = {"rays_per_s": len(o) / t, "seconds": t, "min_seconds": tmin}
    out["speedup_rays_per_s"] = out["skip"]["rays_per_s"] / out["plain"]["rays_per_s"]
    return out


def measure_sampling(run, max_res: int = 160) -> dict:
    grid = sampler.grid_for_box(run.bbox_min, run.bbox_max, max_res)
    dirs = sampler.view_directions(run.train_cameras.forward)
    small = sampler.grid_for_box(run.bbox_min, run.bbox_max, 8)
    sampler.sample_grid_chunked(run.params, run.field_config, small, dirs, progress=False)  # compile
    start = time.perf_counter()
    values = sampler.sample_grid_chunked(run.params, run.field_config, grid, dirs, progress=False)
    seconds = time.perf_counter() - start
    return {"resolution": list(grid.resolution), "n_directions": int(len(dirs)), "seconds": seconds,
            "voxels_per_s": float(np.prod(grid.resolution)) / seconds, "finite": bool(np.isfinite(values).all())}


def occupancy_iou(predicted_alpha: np.ndarray, oracle_alpha: np.ndarray, threshold: float = 0.5) -> float:
    a, b = predicted_alpha > threshold, oracle_alpha > threshold
    return float((a & b).sum() / max((a | b).sum(), 1))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", default=None, help="working folder (default: a temporary one)")
    parser.add_argument("--scene-dir", default=None, help="reuse a generated dataset folder (OUT of data synth)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-res", type=int, default=64, help="oracle grid resolution (default 64)")
    parser.add_argument("--steps", type=int, default=None, help="fit steps (default: the fit default)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=RESULTS)
    args = parser.parse_args(argv)

    load_start = os.getloadavg()
    work = args.work or tempfile.mkdtemp(prefix="bench_nerf_")
    data = args.scene_dir or os.path.join(work, "synth")
    if not args.scene_dir:
        cli.main(["data", "synth", "--out", data, "--num-scenes", "1", "--seed", str(args.seed),
                  "--max-res", str(args.max_res), "--images", "--quiet"])
    name = layout.list_scenes(data)[0]
    scene_dir = os.path.join(data, "nerf", name)
    run_dir = os.path.join(work, "run")

    fit_args = ["nerf", "fit", "--data", scene_dir, "--out", run_dir, "--quiet"]
    if args.steps:
        fit_args += ["--steps", str(args.steps)]
    start = time.perf_counter()
    cli.main(fit_args)
    fit_seconds = time.perf_counter() - start
    with open(os.path.join(run_dir, run_folder.METRICS_FILE)) as f:
        metrics = json.load(f)

    oracle_path = str(layout.features_path(data, name))
    sampled_root = os.path.join(work, "sampled")
    cli.main(["nerf", "sample", "--run", run_dir, "--out", str(layout.features_path(sampled_root, name)),
              "--bbox-from", oracle_path, "--quiet"])
    sampled = layout.load_scene(sampled_root, name)
    oracle = layout.load_scene(data, name)
    iou = occupancy_iou(sampled.alpha, oracle.alpha)

    run = run_folder.load_run(run_dir)
    scene = rays.read_scene(scene_dir)
    training = measure_training(run, scene, args.repeats, run.train_config.batch_rays)
    rendering = measure_rendering(run, scene, args.repeats)
    sampling = measure_sampling(run)
    load_end = os.getloadavg()

    result = {
        "scene": {"name": name, "seed": args.seed, "oracle_resolution": list(oracle.resolution),
                  "n_train_views": metrics["n_train_views"], "n_test_views": metrics["n_test_views"],
                  "image_size": [scene.train.cameras.width, scene.train.cameras.height]},
        "fit": {"psnr_test_db": metrics["psnr_test"], "occupancy_iou_at_0.5": iou,
                "steps": metrics["steps"], "train_seconds": metrics["train_seconds"],
                "wall_seconds_fit_command": fit_seconds, "mean_rays_per_s_during_fit": metrics["rays_per_second"],
                "occupied_fraction": metrics["occupied_fraction"],
                "predicted_occupied_fraction": float((sampled.alpha > 0.5).mean()),
                "oracle_occupied_fraction": float((oracle.alpha > 0.5).mean())},
        "training": training,
        "rendering": rendering,
        "sampling_160": sampling,
        "settings": {"train": dataclasses.asdict(run.train_config), "train_render": dataclasses.asdict(run.train_render_config),
                     "render": dataclasses.asdict(run.render_config),
                     "plain_baseline": dataclasses.asdict(PLAIN), "field_grid": dataclasses.asdict(run.field_config.grid),
                     "width": run.field_config.width},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0],
                    "jax": jax.__version__, "loadavg_start": load_start, "loadavg_end": load_end},
    }
    files.write_json(args.out, result)

    t, r = training, rendering
    rows = [
        ("fit: held-out PSNR (dB)", f"{metrics['psnr_test']:.2f}", "target >= 28"),
        ("fit: occupancy IoU vs oracle (alpha > 0.5)", f"{iou:.3f}", "target >= 0.7"),
        ("fit: steps / train seconds", f"{metrics['steps']} / {metrics['train_seconds']:.0f}", ""),
        ("train step rays/s: skipping", f"{t['skip']['rays_per_s']:.0f}", f"{t['skip']['samples_per_s'] / 1e6:.3f} M samples/s"),
        ("train step rays/s: plain 64 samples", f"{t['plain']['rays_per_s']:.0f}", f"{t['plain']['samples_per_s'] / 1e6:.3f} M samples/s"),
        ("train step trained rays/s: skipping / plain",
         f"{t['skip']['trained_rays_per_s']:.0f} / {t['plain']['trained_rays_per_s']:.0f}",
         f"rays in the loss ({t['skip']['complete_ray_fraction']:.2f} / {t['plain']['complete_ray_fraction']:.2f} of the batch)"),
        ("train speed-up in trained rays/s (same run)", f"{t['speedup_trained_rays_per_s']:.2f}x", "target >= 3x"),
        ("render rays/s: skipping / plain", f"{r['skip']['rays_per_s']:.0f} / {r['plain']['rays_per_s']:.0f}", f"{r['speedup_rays_per_s']:.2f}x"),
        ("sample 160^3-class grid (s)", f"{sampling['seconds']:.1f}", f"{sampling['resolution']}, {sampling['n_directions']} dirs"),
        ("load average start / end", f"{load_start[0]:.1f} / {load_end[0]:.1f}", f"{os.cpu_count()} cpus"),
    ]
    width = max(len(a) for a, _, _ in rows)
    print(f"{'measure':<{width}} | {'value':>14} | note")
    print(f"{'-' * width}-+-{'-' * 14}-+-----")
    for a, b, c in rows:
        print(f"{a:<{width}} | {b:>14} | {c}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
