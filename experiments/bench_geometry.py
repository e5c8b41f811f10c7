"""Benchmark: rotated 3D IoU throughput and NMS time, against shapely in the same run.

    python experiments/bench_geometry.py [--quick] [--out experiments/results/bench_geometry.json]

Boxes are in voxel units of a 160^3 scene (sizes 4-32 voxels, any yaw). NMS runs on two box
sets: "random" (uniform over the scene, most boxes survive) and "clustered" (jittered copies
of 10 objects, like real proposals, few survive). The shapely baseline computes BEV polygon
intersections with shapely 2's vectorised C functions (one call per box row), the fairest
shapely loop; for long runs it stops after a time budget and extrapolates, as the table says.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import shapely

from nerfrpn_jax import files
from nerfrpn_jax.boxes import box_corners_bev, nms_3d, rotated_iou_3d

SCENE = 160.0


def random_boxes(rng, n):
    return np.concatenate(
        [rng.uniform(0, SCENE, (n, 3)), rng.uniform(4, 32, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], 1
    ).astype(np.float32)


def clustered_boxes(rng, n, num_objects=10):
    objects = np.concatenate(
        [rng.uniform(20, 140, (num_objects, 3)), rng.uniform(8, 32, (num_objects, 3)),
         rng.uniform(-np.pi, np.pi, (num_objects, 1))], 1)
    boxes = objects[rng.integers(0, num_objects, n)]
    boxes[:, :3] += rng.normal(0, 2, (n, 3))
    boxes[:, 3:6] *= rng.uniform(0.7, 1.3, (n, 3))
    boxes[:, 6] += rng.normal(0, 0.2, n)
    return boxes.astype(np.float32)


def median_time(fn, repeats):
    fn()  # compile / warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


class ShapelyBoxes:
    """BEV polygons, z ranges and volumes of boxes, for the shapely baseline."""

    def __init__(self, boxes):
        corners = np.asarray(box_corners_bev(boxes), np.float64)
        self.polys = shapely.polygons(corners)
        self.zlo = boxes[:, 2] - boxes[:, 5] / 2
        self.zhi = boxes[:, 2] + boxes[:, 5] / 2
        self.vol = boxes[:, 3] * boxes[:, 4] * boxes[:, 5]

    def iou_row(self, i, cols):
        area = shapely.area(shapely.intersection(self.polys[i], self.polys[cols]))
        dz = np.clip(np.minimum(self.zhi[i], self.zhi[cols]) - np.maximum(self.zlo[i], self.zlo[cols]), 0, None)
        inter = area * dz
        return inter / (self.vol[i] + self.vol[cols] - inter)


def shapely_pairs_per_s(boxes, rows):
    sb = ShapelyBoxes(boxes)
    cols = np.arange(len(boxes))
    start = time.perf_counter()
    for i in range(rows):
        sb.iou_row(i, cols)
    return rows * len(boxes) / (time.perf_counter() - start)


def shapely_nms(boxes, scores, threshold, budget_s):
    """Greedy NMS with shapely IoU rows; returns (seconds, extrapolated, kept indices)."""
    sb = ShapelyBoxes(boxes)
    order = np.argsort(-scores, kind="stable")
    removed = np.zeros(len(boxes), bool)
    keep = []
    start = time.perf_counter()
    for rank, i in enumerate(order):
        if removed[i]:
            continue
        keep.append(int(i))
        rest = order[rank + 1:]
        rest = rest[~removed[rest]]
        if len(rest):
            removed[rest[sb.iou_row(i, rest) > threshold]] = True
        elapsed = time.perf_counter() - start
        if elapsed > budget_s:
            done = rank + 1
            return elapsed * len(boxes) / done, True, None
    return time.perf_counter() - start, False, keep


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats")
    parser.add_argument("--out", default="experiments/results/bench_geometry.json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    repeats = 2 if args.quick else 5
    n_iou = 500 if args.quick else 2500
    nms_sizes = (500, 2000) if args.quick else (2500, 10_000)
    budget = 5.0 if args.quick else 30.0

    rows = []
    boxes = random_boxes(rng, n_iou)
    b = jnp.asarray(boxes)
    t = median_time(lambda: rotated_iou_3d(b, b).block_until_ready(), repeats)
    ours = n_iou * n_iou / t
    base = shapely_pairs_per_s(boxes, rows=20 if args.quick else 100)
    rows.append(dict(task=f"pairwise IoU {n_iou}x{n_iou}", metric="pairs/s", ours=ours, shapely=base,
                     ratio=ours / base, ours_s=t, note="jit, after compilation"))

    for kind, make in (("clustered", clustered_boxes), ("random", random_boxes)):
        for n in nms_sizes:
            boxes = make(rng, n)
            scores = rng.uniform(size=n).astype(np.float32)
            b, s = jnp.asarray(boxes), jnp.asarray(scores)
            t = median_time(lambda: jax.block_until_ready(nms_3d(b, s, 0.1, n)), repeats)
            idx, valid = nms_3d(b, s, 0.1, n)
            kept = int(np.asarray(valid).sum())
            base_t, extrapolated, base_keep = shapely_nms(boxes, scores, 0.1, budget)
            agree = None if base_keep is None else base_keep == list(np.asarray(idx)[np.asarray(valid)])
            rows.append(dict(task=f"NMS {n} {kind} boxes (thr 0.1, {kept} kept)", metric="ms", ours=t * 1e3,
                             shapely=base_t * 1e3, ratio=base_t / t, ours_s=t,
                             note=("shapely extrapolated" if extrapolated else f"same kept set: {agree}")))

    print(f"\nbench_geometry on {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"jax {jax.__version__} ({jax.default_backend()})")
    print(f"{'task':<46} {'metric':<8} {'ours':>12} {'shapely':>12} {'speed-up':>9}  note")
    for r in rows:
        print(f"{r['task']:<46} {r['metric']:<8} {r['ours']:>12.4g} {r['shapely']:>12.4g} {r['ratio']:>8.1f}x  {r['note']}")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    payload = dict(device=jax.default_backend(), cpu_count=os.cpu_count(), jax=jax.__version__,
                   quick=args.quick, rows=rows)
    files.write_json(args.out, payload)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
