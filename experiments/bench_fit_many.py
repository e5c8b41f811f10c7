"""Benchmark of `nerf fit-many`: scenes per hour for K = 1 (one `nerf fit` after another) and
for fit-many with K = 1, 2, 4, 8 scenes per step, in the same run, with held-out PSNR per scene
against the single fits and peak memory per configuration.

Steps:

1. Generate rooms with posed images (``nerfrpn data synth --images``; reused with --data).
2. Baseline: `nerfrpn_jax.nerf.fit.fit` on each room in turn, the `TrainConfig` defaults but
   --steps and --batch-rays.
3. `nerfrpn_jax.nerf.fit_many.fit_many` of all rooms with the same settings for each K; a
   configuration ``KxP`` in --ks (e.g. ``1x2``) runs fit-many with K scenes per step in each of
   P processes on 127.0.0.1 (`nerfrpn_jax.distributed`, scene i to process i % P), the way to
   use more cores than one step keeps busy.

Each configuration runs in its own subprocess(es) (its own compiles, its peak resident memory
from ``ru_maxrss``, summed over processes) one after another; time is the configuration's wall
clock from the first scene read to the last run folder written, compiles included (what a user
waits for; with P processes the slowest one's, which all meet at fit-many's final barrier).
Scenes per hour = rooms / time. PSNR: held-out, per room, minus the baseline's.

Writes a table to stdout and experiments/results/bench_fit_many.json (with the sizes, the
machine and the load average at the start and end: timings on a shared CPU are noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_fit_many.json")


def _one(args) -> None:
    """Child: one configuration (or one process of it); prints a JSON line."""
    import dataclasses

    if args.num_processes > 1:
        from nerfrpn_jax import distributed

        distributed.initialize(distributed.resolve_settings(
            coordinator_address=f"127.0.0.1:{args.port}", num_processes=args.num_processes,
            process_id=args.process_id, environ={}))
    import jax

    from nerfrpn_jax.nerf import fit, fit_many
    from nerfrpn_jax.nerf.fit_config import TrainConfig

    config = dataclasses.replace(TrainConfig(), steps=args.steps, batch_rays=args.batch_rays)
    data = os.path.join(args.data, "nerf")
    names = fit_many.list_scene_dirs(data)[: args.num_scenes]
    start = time.perf_counter()
    psnrs = {}
    if args.one == "fit":
        for name in names:
            m = fit.fit(os.path.join(data, name), os.path.join(args.work, name), config, progress=False)
            psnrs[name] = m["psnr_test"]
    else:
        subset = os.path.join(args.work, "data")
        os.makedirs(subset, exist_ok=True)
        for name in names:  # the first num_scenes rooms only
            if not os.path.exists(os.path.join(subset, name)):
                os.symlink(os.path.abspath(os.path.join(data, name)), os.path.join(subset, name))
        summary = fit_many.fit_many(subset, os.path.join(args.work, "runs"), config,
                                    scenes_per_step=int(args.one), progress=False)
        psnrs = {s["name"]: s["psnr_test"] for s in summary.get("scenes", [])}  # process 0's
    seconds = time.perf_counter() - start
    result = {"seconds": seconds, "psnr": psnrs, "devices": len(jax.local_devices()),
              "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    from nerfrpn_jax import files

    files.write_json(os.path.join(args.work, f"result_{args.process_id}.json"), result)  # kept per run
    print(json.dumps(result))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=None, help="a `data synth --images` folder to reuse")
    parser.add_argument("--work", default=None, help="working folder (default: a temporary one)")
    parser.add_argument("--num-scenes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=32)
    parser.add_argument("--views-general", type=int, default=16)
    parser.add_argument("--views-per-object", type=int, default=1)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--batch-rays", type=int, default=512)
    parser.add_argument("--ks", default="1,2,4,8", help="fit-many configurations to measure: K, or KxP (K per step in each of P processes)")
    parser.add_argument("--out", default=RESULTS)
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)  # child mode: "fit" or K
    parser.add_argument("--num-processes", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        _one(args)
        return 0

    work = args.work or tempfile.mkdtemp(prefix="bench_fit_many_")
    load_start = os.getloadavg()
    data = args.data or os.path.join(work, "synth")
    if not os.path.isdir(os.path.join(data, "nerf")):
        from nerfrpn_jax.data.synth.generate import SynthConfig, generate_dataset
        from nerfrpn_jax.data.synth.transforms import ViewConfig

        views = ViewConfig(general=args.views_general, per_object=args.views_per_object, size=args.image_size)
        synth = SynthConfig(num_scenes=args.num_scenes, seed=args.seed, max_res=32, images=True, views=views)
        generate_dataset(data, synth, progress=False)
    runs = {}
    for one in ["fit", *args.ks.split(",")]:
        k, _, p = one.partition("x")
        n_proc, port = int(p or 1), _free_port()
        cmds = [[sys.executable, os.path.abspath(__file__), "--one", k, "--data", data,
                 "--work", os.path.join(work, f"run_{one}"), "--num-scenes", str(args.num_scenes),
                 "--steps", str(args.steps), "--batch-rays", str(args.batch_rays),
                 "--num-processes", str(n_proc), "--process-id", str(i), "--port", str(port)]
                for i in range(n_proc)]
        procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]
        outs = [proc.communicate() for proc in procs]
        if any(proc.returncode for proc in procs):
            print("\n".join(err[-3000:] for _, err in outs), file=sys.stderr)
            return 1
        parts = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
        runs[one] = {"seconds": max(r["seconds"] for r in parts), "psnr": parts[0]["psnr"],
                     "devices": parts[0]["devices"], "processes": n_proc,
                     "peak_rss_mib": sum(r["peak_rss_mib"] for r in parts)}
        print(f"{one}: {runs[one]['seconds']:.0f} s", flush=True)

    base = runs["fit"]
    rows = []
    for one, r in runs.items():
        diffs = [r["psnr"][n] - base["psnr"][n] for n in base["psnr"]]
        k, _, p = one.partition("x")
        rows.append({
            "config": ("nerf fit, one after another" if one == "fit"
                       else f"fit-many K={k}" + (f" x {p} processes" if p else "")),
            "scenes_per_step": 1 if one == "fit" else int(k),
            "processes": r["processes"],
            "seconds": r["seconds"],
            "scenes_per_hour": len(r["psnr"]) / r["seconds"] * 3600,
            "speedup": base["seconds"] / r["seconds"],
            "psnr_mean": sum(r["psnr"].values()) / len(r["psnr"]),
            "psnr_minus_single_max_abs": max(abs(d) for d in diffs),
            "peak_rss_mib": r["peak_rss_mib"],
            "psnr_per_scene": r["psnr"],
        })
    result = {
        "sizes": {"num_scenes": args.num_scenes, "image_size": args.image_size,
                  "views_general": args.views_general, "views_per_object": args.views_per_object,
                  "steps": args.steps, "batch_rays": args.batch_rays,
                  "other settings": "TrainConfig / default grid, render and occupancy configs of nerf fit"},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "devices": base["devices"],
                    "load_average_start": load_start, "load_average_end": os.getloadavg()},
        "rows": rows,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    from nerfrpn_jax import files

    files.write_json(args.out, result)
    print(f"{'configuration':<34} | {'s':>6} | {'scenes/h':>8} | {'x':>5} | {'PSNR':>6} | "
          f"{'|dPSNR| max':>11} | {'peak MiB':>8}")
    print("-" * 98)
    for r in rows:
        print(f"{r['config']:<34} | {r['seconds']:>6.0f} | {r['scenes_per_hour']:>8.1f} | "
              f"{r['speedup']:>5.2f} | {r['psnr_mean']:>6.2f} | {r['psnr_minus_single_max_abs']:>11.3f} | "
              f"{r['peak_rss_mib']:>8.0f}")
    print(f"load average {load_start} -> {os.getloadavg()}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
