"""Benchmark: procedural room generation, oracle grids and posed-image rendering.

    python experiments/bench_synth.py [--quick] [--out experiments/results/bench_synth.json]

Measures, on the same machine in the same run:

* oracle grid at max-res 64 (and 160): seconds per scene for the whole `generate_scene`
  (layout + analytic occupancy + albedo), median over several seeds; baseline: brute-force
  supersampling (4^3 inside tests per voxel over every part's block), with the mean
  absolute alpha difference between the two;
* 150 views of 128 x 128 (trajectory + render + PNG/transforms.json writing), seconds per
  room (wall clock, and process CPU time, which a loaded shared machine distorts less);
  baseline for the ray casting itself: trimesh's `RayMeshIntersector.intersects_first`
  against our direct embreex call on the same rays (Mrays/s).

The machine is shared: figures from different runs can differ by 2x; compare within a run.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.data.synth.cameras import Intrinsics, trajectory, world_rays
from nerfrpn_jax.data.synth.voxelize import voxelize_alpha
from nerfrpn_jax.data.synth.primitives import BOX
from nerfrpn_jax.data.synth.scene import generate_scene
from nerfrpn_jax.data.synth.transforms import ViewConfig, write_nerf_scene


def supersampled_alpha(parts, frame, s: int = 4) -> np.ndarray:
    """Baseline oracle: fraction of s^3 sub-samples per voxel inside any part (capped sum)."""
    v = float(frame.voxel_size[0])
    res = np.asarray(frame.resolution)
    origin = np.asarray(frame.bbox_min)
    alpha = np.zeros(tuple(res), np.float32)
    lo, hi = parts.world_aabb()
    i0 = np.clip(np.floor((lo - origin) / v).astype(int), 0, res)
    i1 = np.clip(np.ceil((hi - origin) / v).astype(int), 0, res)
    sub = (np.arange(s) + 0.5) / s
    for p in range(len(parts)):
        if (i1[p] <= i0[p]).any():
            continue
        axes = []
        for a in range(3):
            cells = np.arange(i0[p, a], i1[p, a])[:, None] + sub[None]  # sub-sample positions, voxels
            axes.append(origin[a] + cells.reshape(-1) * v - parts.centre[p, a])
        dx, dy, dz = np.meshgrid(*axes, indexing="ij")
        c, sn = np.cos(parts.yaw[p]), np.sin(parts.yaw[p])
        lx, ly = c * dx + sn * dy, -sn * dx + c * dy
        half = 0.5 * parts.size[p]
        in_z = np.abs(dz) <= half[2]
        if parts.kind[p] == BOX:
            inside = (np.abs(lx) <= half[0]) & (np.abs(ly) <= half[1]) & in_z
        else:
            t = np.clip(dz / parts.size[p, 2] + 0.5, 0, 1)
            scale = parts.taper[p, 0] + (parts.taper[p, 1] - parts.taper[p, 0]) * t
            inside = ((lx / half[0]) ** 2 + (ly / half[1]) ** 2 <= scale**2) & in_z
        n = i1[p] - i0[p]
        frac = inside.reshape(n[0], s, n[1], s, n[2], s).mean(axis=(1, 3, 5))
        sl = tuple(slice(i0[p, a], i1[p, a]) for a in range(3))
        alpha[sl] += frac
    return np.minimum(alpha, 1.0)


def bench_grids(seeds, max_res: int) -> dict:
    generate_scene(seeds[0], max_res)  # warm-up (jax compiles the box conversions once)
    total, cpu, raster, baseline, diffs = [], [], [], [], []
    for seed in seeds:
        t0, c0 = time.perf_counter(), time.process_time()
        scene = generate_scene(seed, max_res)
        total.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        alpha, _ = voxelize_alpha(scene.parts, scene.frame)
        raster.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref = supersampled_alpha(scene.parts, scene.frame)
        baseline.append(time.perf_counter() - t0)
        diffs.append(float(np.abs(ref - alpha).mean()))
    return {
        "max_res": max_res,
        "scenes": len(seeds),
        "generate_scene_s_median": float(np.median(total)),
        "generate_scene_s_max": float(np.max(total)),
        "generate_scene_cpu_s_median": float(np.median(cpu)),
        "analytic_occupancy_s_median": float(np.median(raster)),
        "supersample4_occupancy_s_median": float(np.median(baseline)),
        "mean_abs_alpha_diff_vs_supersample4": float(np.mean(diffs)),
    }


def bench_views(seeds, n_general: int, per_object: int, size: int) -> dict:
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    per_room, cpu_room, n_views, ours, wrapper = [], [], [], [], []
    for seed in seeds:
        scene = generate_scene(seed, 64)
        scene.mesh  # built outside the timing (it is part of the grid step's scene object)
        # Choose per_object so the room has about n_general + per_object * N views.
        with tempfile.TemporaryDirectory() as tmp:
            t0, c0 = time.perf_counter(), time.process_time()
            tr = write_nerf_scene(scene, tmp, ViewConfig(general=n_general, per_object=per_object, size=size))
            per_room.append(time.perf_counter() - t0)
            cpu_room.append(time.process_time() - c0)
        n_views.append(len(tr["frames"]))
        c2w, _, _ = trajectory(scene, np.random.default_rng(0), 16, 0, 70.0)
        intr = Intrinsics.from_fov(size, size, 70.0)
        rays = [world_rays(intr, c) for c in c2w]
        o = np.concatenate([r[0] for r in rays])
        d = np.concatenate([r[1] for r in rays])
        t0 = time.perf_counter()
        scene.mesh.cast(o, d)
        ours.append(len(o) / (time.perf_counter() - t0) / 1e6)
        intersector = RayMeshIntersector(scene.mesh.mesh)
        intersector.intersects_first(o[:1000], d[:1000])  # builds its BVH
        t0 = time.perf_counter()
        intersector.intersects_first(o, d)
        wrapper.append(len(o) / (time.perf_counter() - t0) / 1e6)
    seconds_per_150 = [t * 150.0 / n for t, n in zip(per_room, n_views)]
    cpu_per_150 = [t * 150.0 / n for t, n in zip(cpu_room, n_views)]
    return {
        "image_size": size,
        "views_per_room_median": float(np.median(n_views)),
        "seconds_per_room_median": float(np.median(per_room)),
        "seconds_per_150_views_median": float(np.median(seconds_per_150)),
        "cpu_seconds_per_150_views_median": float(np.median(cpu_per_150)),
        "cast_mrays_per_s_embreex_direct": float(np.median(ours)),
        "cast_mrays_per_s_trimesh_wrapper": float(np.median(wrapper)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="fewer rooms")
    parser.add_argument("--out", default="experiments/results/bench_synth.json")
    args = parser.parse_args()
    seeds = list(range(3 if args.quick else 8))
    results = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        },
        "grid_64": bench_grids(seeds, 64),
        "grid_160": bench_grids(seeds[:2 if args.quick else 4], 160),
        "views_128": bench_views(seeds[:2 if args.quick else 4], n_general=100, per_object=4, size=128),
    }
    g64, g160, v = results["grid_64"], results["grid_160"], results["views_128"]
    rows = [
        ("oracle grid, max-res 64: generate_scene (s/room)", g64["generate_scene_s_median"],
         f'target < 2; CPU time {g64["generate_scene_cpu_s_median"]:.3f} s'),
        ("  occupancy only: analytic / supersample 4^3 (s)",
         f'{g64["analytic_occupancy_s_median"]:.3f} / {g64["supersample4_occupancy_s_median"]:.3f}',
         f'mean |d alpha| {g64["mean_abs_alpha_diff_vs_supersample4"]:.4f}'),
        ("oracle grid, max-res 160: generate_scene (s/room)", g160["generate_scene_s_median"], ""),
        ("  occupancy only: analytic / supersample 4^3 (s)",
         f'{g160["analytic_occupancy_s_median"]:.3f} / {g160["supersample4_occupancy_s_median"]:.3f}',
         f'mean |d alpha| {g160["mean_abs_alpha_diff_vs_supersample4"]:.4f}'),
        ("150 views 128x128 incl. PNGs (s/room)", v["seconds_per_150_views_median"],
         f'target < 10; CPU time {v["cpu_seconds_per_150_views_median"]:.2f} s'),
        ("ray cast Mrays/s: embreex direct / trimesh wrapper",
         f'{v["cast_mrays_per_s_embreex_direct"]:.2f} / {v["cast_mrays_per_s_trimesh_wrapper"]:.2f}', ""),
    ]
    load = results["machine"]["load_avg_1min"]
    print(f"| measure | value | note |  (load avg {load:.1f} on {os.cpu_count()} CPUs)")
    print("|---|---|---|")
    for name, value, note in rows:
        value = f"{value:.3f}" if isinstance(value, float) else value
        print(f"| {name} | {value} | {note} |")
    files.write_json(args.out, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
