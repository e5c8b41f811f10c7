"""Benchmark: detection time per scene by stage, and peak memory, on this CPU.

    python experiments/bench_detect.py [--quick] [--cases A,B] [--checkpoint CKPT] \
        [--out experiments/results/bench_detect.json]

Cases, each in its own process (so its peak RSS is its own), on a procedural 5 x 5 x 5 m
room from `nerfrpn_jax.data.synth` (oracle grid, cubic: 64^3 or 160^3 voxels):

* ``cpu_model_64`` / ``cpu_model_160``: the shipped CPU model (FCOS + VGG19 of
  configs/synth_fcos_tiny.py, trained at 64 voxels); its weights when it is installed,
  else random weights (the run says which; ``--checkpoint`` times another trained model, e.g. the
  one shipped before, as a baseline), one view (``--tta none``). A 160-voxel room is
  resampled to 64 first. ``cpu_model_tta_64``: the same with flip test-time augmentation
  (four mirrored views, one after another, then box fusion: the shipped default).
* ``paper_vgg19_fcos_160``: the paper's VGG19-FCOS (256 channels, 4 head convs, 3D-FRONT
  settings, 2500 proposals, NMS 0.1) on a 160-voxel room, random weights.
* ``threshold_64`` / ``threshold_160``: the classical baseline on the same rooms (the
  baseline of this benchmark: what a detector without learning costs).
* ``sampling_64`` / ``sampling_160``: sampling a (random) hash-grid NeRF on those grids
  (`nerfrpn_jax.nerf.sampler.sample_grid`, 32 view directions), the step before detection
  for a NeRF input.

Times are medians of ``repeats`` runs after one compiling run; compile time is reported
apart. Post-processing time depends on how many boxes survive the score ranking and NMS,
so with random weights it is indicative only. Peak memory is the process's maximum RSS
(``ru_maxrss``), compilation included.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np

from nerfrpn_jax import files

CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")

CASES = ("sampling_64", "threshold_64", "cpu_model_64", "cpu_model_tta_64", "sampling_160", "threshold_160",
         "cpu_model_160", "paper_vgg19_fcos_160")
QUICK_CASES = ("sampling_32", "threshold_32", "cpu_model_32")
ROOM_SEED = 7
ROOM_SIZE = (5.0, 5.0, 5.0)  # metres: a cubic grid, max_res^3 voxels like the paper's 160^3


def room(max_res: int):
    from nerfrpn_jax.data.synth.scene import generate_scene
    from nerfrpn_jax.detect.sources import GridInput

    scene = generate_scene(ROOM_SEED, max_res, name=f"bench_room_{max_res}", room_size=ROOM_SIZE)
    grid = np.asarray(scene.rgbsigma, np.float32)  # density convention "alpha"
    return GridInput(scene.name, grid, scene.frame, "alpha", scene.boxes_voxel, "synth")


def _median(values):
    return float(np.median(values)) if values else None


def bench_model(case: str, repeats: int, checkpoint: str | None = None) -> dict:
    from nerfrpn_jax.detect import inference
    from nerfrpn_jax.testing import random_model
    from nerfrpn_jax.train.config_utils import load_config
    from nerfrpn_jax.train.trained_model import ShippedModelMissing, load_model

    max_res = int(case.rsplit("_", 1)[1])
    weights = "random"
    if case.startswith("paper"):
        model = random_model(load_config(os.path.join(CONFIGS, "fcos_vgg19.py:front3d")))
    else:
        try:
            model = load_model(checkpoint)
            weights = f"{'shipped' if model.shipped else 'checkpoint'} ({model.path})"
        except ShippedModelMissing:
            model = random_model(load_config(os.path.join(CONFIGS, "synth_fcos_tiny.py")))
    tta = "flips" if "_tta_" in case else "none"
    method = inference.ModelMethod(model, tta=tta)
    item = room(max_res)
    first = method.detect(item)
    runs = [method.detect(item) for _ in range(repeats)]
    stages = sorted(k for k in first.timings if not k.endswith("_compile"))
    result = {
        "weights": weights,
        "config": str(model.config.get("name", "")),
        "stage": method.stage,
        "tta": tta,
        "grid": list(item.frame.resolution),
        "resampled": first.info["resampled_shape"],
        "padded": first.info["padded_shape"],
        "num_proposals": len(first),
        "stages_s": {s: _median([r.timings[s] for r in runs]) for s in stages},
        "compile_s": {s: first.timings.get(f"{s}_compile", 0.0) for s in stages},
    }
    result["total_s"] = float(sum(result["stages_s"].values()))
    return result


def bench_threshold(case: str, repeats: int) -> dict:
    from nerfrpn_jax.detect.baseline import ThresholdMethod

    item = room(int(case.rsplit("_", 1)[1]))
    method = ThresholdMethod()
    first = method.detect(item)
    times = [method.detect(item).timings["threshold"] for _ in range(repeats)]
    return {"grid": list(item.frame.resolution), "num_proposals": len(first),
            "stages_s": {"threshold": _median(times)}, "total_s": _median(times),
            "compile_s": {"threshold": max(first.timings["threshold"] - _median(times), 0.0)}}


def bench_sampling(case: str, repeats: int) -> dict:
    import jax

    from nerfrpn_jax.nerf import field as field_lib
    from nerfrpn_jax.nerf import sampler
    from nerfrpn_jax.nerf.fit_config import default_field_config

    max_res = int(case.rsplit("_", 1)[1])
    frame = room(max_res).frame
    field_config = default_field_config(frame.bbox_min, frame.bbox_max, 0.05)
    params = field_lib.init_field(jax.random.PRNGKey(0), field_config)
    directions = sampler.sphere_directions(32)
    fn = jax.jit(lambda p: sampler.sample_grid(p, field_config, frame, directions))
    t0 = time.perf_counter()
    compiled = fn.lower(params).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(params))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(params))
        times.append(time.perf_counter() - t0)
    return {"grid": list(frame.resolution), "directions": 32, "stages_s": {"sampling": _median(times)},
            "total_s": _median(times), "compile_s": {"sampling": compile_s}}


def run_case(case: str, repeats: int, checkpoint: str | None = None) -> dict:
    t0 = time.perf_counter()
    if case.startswith("sampling"):
        result = bench_sampling(case, repeats)
    elif case.startswith("threshold"):
        result = bench_threshold(case, repeats)
    else:
        result = bench_model(case, repeats, checkpoint)
    result["case"] = case
    result["repeats"] = repeats
    usage = resource.getrusage(resource.RUSAGE_SELF)
    result["peak_rss_mb"] = usage.ru_maxrss / 1024.0
    result["wall_s"] = time.perf_counter() - t0
    result["process_cpu_s"] = usage.ru_utime + usage.ru_stime
    return result


def _table(results: list[dict]) -> str:
    head = (f"{'case':22s} {'grid':>12s} {'sampling':>9s} {'resample':>9s} {'backbone+head':>14s} "
            f"{'postproc':>9s} {'fusion':>7s} {'threshold':>10s} {'total s':>8s} {'compile s':>10s} {'peak RSS MB':>12s}")
    lines = [head, "-" * len(head)]
    for r in results:
        if "error" in r:
            lines.append(f"{r['case']:22s} failed: {r['error']}")
            continue
        s = r["stages_s"]
        cell = lambda k: f"{s[k]:.3f}" if k in s else "-"  # noqa: E731
        grid = "x".join(map(str, r["grid"]))
        lines.append(f"{r['case']:22s} {grid:>12s} {cell('sampling'):>9s} {cell('resample'):>9s} "
                     f"{cell('backbone_head'):>14s} {cell('postprocess'):>9s} {cell('fusion'):>7s} {cell('threshold'):>10s} "
                     f"{r['total_s']:8.3f} {sum(r['compile_s'].values()):10.1f} {r['peak_rss_mb']:12.0f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="32-voxel room, tiny model only, 1 repeat")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per case (default 3; quick 1)")
    parser.add_argument("--out", default=None,
                        help="JSON path (default experiments/results/bench_detect.json; "
                             "quick: bench_detect_quick.json)")
    parser.add_argument("--cases", default=None, help=f"comma-separated subset of {', '.join(CASES)}")
    parser.add_argument("--checkpoint", default=None,
                        help="the cpu_model cases' model: a training workdir or step folder (default: shipped)")
    parser.add_argument("--case", default=None, help=argparse.SUPPRESS)  # one case, in a child process
    args = parser.parse_args(argv)
    cases = QUICK_CASES if args.quick else CASES
    if args.cases:
        cases = tuple(args.cases.split(","))
        unknown = sorted(set(cases) - set(CASES) - set(QUICK_CASES))
        if unknown:
            parser.error(f"--cases: unknown {', '.join(unknown)}; known: {', '.join(CASES)}")
    repeats = args.repeats or (1 if args.quick else 3)
    if args.case:
        print(json.dumps(run_case(args.case, repeats, args.checkpoint)))
        return 0

    here = os.path.dirname(os.path.abspath(__file__))
    name = "bench_detect_quick.json" if args.quick else "bench_detect.json"
    out = args.out or os.path.join(here, "results", name)
    load = os.getloadavg()
    print(f"load average {load[0]:.1f} on {os.cpu_count()} CPUs (timings are only comparable within one run)")
    results = []
    for case in cases:
        print(f"running {case} ...", flush=True)
        command = [sys.executable, os.path.abspath(__file__), "--case", case, "--repeats", str(repeats)]
        command += ["--checkpoint", args.checkpoint] if args.checkpoint else []
        proc = subprocess.run(command, capture_output=True, text=True)
        if proc.returncode != 0:
            error = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"
            results.append({"case": case, "error": error})
        else:
            results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(_table(results[-1:]).splitlines()[-1], flush=True)
    table = _table(results)
    print()
    print(table)
    record = {
        "benchmark": "bench_detect",
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "python": sys.version.split()[0], "load_average_at_start": load},
        "quick": bool(args.quick),
        "repeats": repeats,
        "checkpoint": args.checkpoint or "shipped",
        "note": "medians after one compiling run; each case in its own process "
                "(peak RSS includes compilation)",
        "results": results,
        "table": table,
    }
    files.write_json(out, record)
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
