"""Benchmark: train steps/s and peak memory of the pmapped train step (nerfrpn_jax.train).

    python experiments/bench_train.py [--quick] [--skip-paper] [--out experiments/results/bench_train.json]

Cases, each in its own subprocess (XLA flags must be set before jax starts, and each process
reports its own peak memory):

* ``cpu_1dev`` / ``cpu_2dev``: configs/synth_fcos_tiny.py (the CPU config) on procedural rooms
  at max-res 64 (grids padded to 64^3), global batch 2 on 1 device and on 2 forced host devices
  (``--xla_force_host_platform_device_count=2``; on a 2-core CPU the two "devices" share the
  cores, so this measures the data-parallel overhead, not a speed-up). 1 device is the baseline.
* ``paper_160`` / ``paper_160_remat``: configs/fcos_vgg19.py (the paper's VGG19 + FCOS, 256
  channels) at 160^3, batch 1, without and with rematerialisation of the backbone stages
  (``model.remat``), augmentation on.

Each case compiles the step once (time reported), runs one warm-up step, then times
``steps`` steps (median and mean). Memory: the process's peak RSS (``ru_maxrss``, compile
included) and XLA's compiled temp allocation of the step (``memory_analysis``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from nerfrpn_jax import files

REPO = Path(__file__).resolve().parents[1]
CASES = {
    "cpu_1dev": dict(config="configs/synth_fcos_tiny.py", data="synth64", devices=1, batch=2, remat=False),
    "cpu_2dev": dict(config="configs/synth_fcos_tiny.py", data="synth64", devices=2, batch=2, remat=False),
    "paper_160": dict(config="configs/fcos_vgg19.py", data="synth160", devices=1, batch=1, remat=False),
    "paper_160_remat": dict(config="configs/fcos_vgg19.py", data="synth160", devices=1, batch=1, remat=True),
}
DATA = {"synth64": dict(max_res=64, num_scenes=6), "synth160": dict(max_res=160, num_scenes=3)}


def run_child(case: str, data_root: str, steps: int) -> dict:
    """Runs one case in this process (called with ``--child``) and returns its measurements."""
    import resource

    import jax
    import numpy as np

    from nerfrpn_jax.train import input_pipeline as ip
    from nerfrpn_jax.train import optim
    from nerfrpn_jax.train import step as step_lib
    from nerfrpn_jax.train.cli import resolve_config
    from nerfrpn_jax.train.model import build_trainable
    from nerfrpn_jax.models.parameters import count_parameters
    from nerfrpn_jax.train.state import create_train_state, replicate

    spec = CASES[case]
    overrides = [("data.root", data_root), ("train.batch_size", str(spec["batch"])),
                 ("model.remat", str(spec["remat"])), ("data.density", "")]
    config = resolve_config(str(REPO / spec["config"]), overrides)
    devices = jax.local_devices()[: spec["devices"]]
    assert len(devices) == spec["devices"], f"{case}: needs {spec['devices']} devices, found {jax.local_devices()}"
    augment = step_lib.augment_kwargs(config.augment)
    names = ip.load_split_names(data_root, "", "train")
    info = ip.scan_split(data_root, names, square_xy=augment["p_rot90"] > 0)
    batches = ip.TrainBatches(ip.SceneSource(data_root, cache_size=16), info, seed=0, global_batch=spec["batch"],
                              process_index=0, process_count=1, local_devices=len(devices), prefetch=0)
    model = build_trainable(config)
    tx = optim.make_optimizer(config.optim)
    example = jax.tree.map(lambda x: x[0], batches.batch(0).arrays)
    t0 = time.perf_counter()
    state = create_train_state(model, tx, example, config.seed)
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    p_state = replicate(state, devices, axis_name=step_lib.AXIS_NAME)
    step = step_lib.pmap_train_step(
        step_lib.make_train_step(model, tx, optim.make_schedule(config.optim, 1000), augment=augment), devices=devices)
    host_batches = [batches.batch(k).arrays for k in range(steps + 1)]
    t0 = time.perf_counter()
    compiled = step.lower(p_state, host_batches[0]).compile()
    compile_s = time.perf_counter() - t0
    memory = compiled.memory_analysis()
    temp_mb = getattr(memory, "temp_size_in_bytes", 0) / 2**20 if memory is not None else float("nan")
    p_state, metrics = compiled(p_state, host_batches[0])  # warm-up
    jax.block_until_ready(metrics)
    times = []
    for k in range(1, steps + 1):
        t0 = time.perf_counter()
        p_state, metrics = compiled(p_state, host_batches[k])
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    loss = float(np.asarray(metrics["loss"])[0])
    return {
        "case": case, **spec, "grid": list(info.pad_shape), "params": count_parameters(state.params),
        "init_s": init_s, "compile_s": compile_s, "step_s_median": float(np.median(times)),
        "step_s_mean": float(np.mean(times)), "steps_per_s": 1.0 / float(np.median(times)),
        "scenes_per_s": spec["batch"] / float(np.median(times)), "timed_steps": steps,
        "xla_temp_mb": temp_mb, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "last_loss": loss, "finite": bool(np.asarray(metrics["finite"])[0]),
    }


def make_data(root: Path, name: str) -> Path:
    from nerfrpn_jax.data.synth.generate import SynthConfig, generate_dataset

    out = root / name
    if not (out / "synth_split.npz").is_file():
        spec = DATA[name]
        generate_dataset(out, SynthConfig(num_scenes=spec["num_scenes"], seed=0, max_res=spec["max_res"]),
                         progress=False)
    return out


def run_case(case: str, data_root: Path, steps: int, timeout: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="2")
    env.pop("XLA_FLAGS", None)
    if CASES[case]["devices"] > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={CASES[case]['devices']}"
    cmd = [sys.executable, __file__, "--child", case, "--data", str(data_root), "--steps", str(steps)]
    start = time.perf_counter()
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0:
        raise RuntimeError(f"{case} failed:\n{result.stderr[-3000:]}")
    out = json.loads(result.stdout.strip().splitlines()[-1])
    out["wall_s"] = time.perf_counter() - start
    return out


def format_table(rows: list[dict]) -> str:
    head = ("| case | config | grid | devices | batch | remat | params | compile s | step s | steps/s | "
            "scenes/s | XLA temp MB | peak RSS MB |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            f"| {r['case']} | {Path(r['config']).name} | {'x'.join(map(str, r['grid']))} | {r['devices']} | "
            f"{r['batch']} | {r['remat']} | {r['params']:,} | {r['compile_s']:.1f} | {r['step_s_median']:.3f} | "
            f"{r['steps_per_s']:.3g} | {r['scenes_per_s']:.3g} | {r['xla_temp_mb']:.0f} | {r['peak_rss_mb']:.0f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer timed steps (CPU 3, paper 1)")
    parser.add_argument("--skip-paper", action="store_true", help="only the CPU config cases")
    parser.add_argument("--out", default=str(REPO / "experiments" / "results" / "bench_train.json"))
    parser.add_argument("--data-dir", default=None, help="where to generate the synthetic data (default: a temp dir)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--data", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_child(args.child, args.data, args.steps)))
        return

    cases = [c for c in CASES if not (args.skip_paper and c.startswith("paper"))]
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        data_dir = Path(args.data_dir or tmp)
        rows = []
        for case in cases:
            root = make_data(data_dir, CASES[case]["data"])
            steps = (3 if args.quick else 20) if case.startswith("cpu") else (1 if args.quick else 3)
            print(f"running {case} ({steps} timed steps) ...", flush=True)
            rows.append(run_case(case, root, steps, timeout=3600))
    table = format_table(rows)
    print(table)
    by_case = {r["case"]: r for r in rows}
    notes = {}
    if "cpu_1dev" in by_case and "cpu_2dev" in by_case:
        notes["cpu_2dev_over_1dev_steps_per_s"] = by_case["cpu_2dev"]["steps_per_s"] / by_case["cpu_1dev"]["steps_per_s"]
    if "paper_160" in by_case and "paper_160_remat" in by_case:
        notes["remat_temp_memory_ratio"] = by_case["paper_160_remat"]["xla_temp_mb"] / max(by_case["paper_160"]["xla_temp_mb"], 1e-9)
        notes["remat_step_time_ratio"] = by_case["paper_160_remat"]["step_s_median"] / by_case["paper_160"]["step_s_median"]
    for k, v in notes.items():
        print(f"{k}: {v:.3f}")
    payload = {
        "benchmark": "bench_train", "quick": args.quick, "machine": {"platform": platform.platform(),
                                                                       "cpus": os.cpu_count(),
                                                                       "load_avg_at_end": os.getloadavg()},
        "cases": rows, "ratios": notes, "table": table,
    }
    out = Path(args.out)
    files.write_json(out, payload)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
