"""How far our float32 densities of an instant-ngp snapshot are from a float64 evaluation.

    python experiments/ngp_precision.py [--points 20000] [--out experiments/results/ngp_precision.json]

For each aabb_scale a snapshot-shaped field (instant-ngp's NeRF-RPN-era encoding: 16 levels x 2
features, 2^19 table, base resolution 16, per_level_scale from 2048 * aabb_scale; 64-wide
MLPs; fp16-rounded weights) is built with random tables of two roughnesses, and log density is
evaluated at world points

* our way: `nerfrpn_jax.nerf.field.geometry` (float32 world points, float32 positions on
  every level, like instant-ngp's fp32 positions), and
* in float64: the same formulas in numpy float64 (world -> instant-ngp space -> unit cube ->
  level positions -> the same vertices' table rows -> trilinear blend -> MLP),

over the scene's unit cube (the middle 1 / aabb_scale of the field per axis, where a capture's
cameras and objects are) and over the whole cube. The finest level has 2048 * aabb_scale cells
per side, so at aabb_scale 128 a float32 position there carries ~1/64 cell of rounding.

"rough" tables are i.i.d. N(0, 0.1^2) per entry (every vertex independent: the worst case);
"smooth" ones hold a smooth function of the vertex position (a trained field is in between).
The difference is linear in how fast log density changes per cell, so it is also given relative
to the spread (standard deviation) of log density over the same points ("rel").
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nerfrpn_jax import files  # noqa: E402
from nerfrpn_jax.nerf import field as field_lib  # noqa: E402
from nerfrpn_jax.nerf import hashgrid, ngp_snapshot  # noqa: E402

AABB_SCALES = (1, 8, 32, 128)
SCALE, OFFSET = 0.33, (0.5, 0.5, 0.5)  # instant-ngp's default dataset frame


def reference_log_density(params, config, points) -> np.ndarray:
    """(N,) float64 log density (density MLP output 0) at float64 world points."""
    grid = config.grid
    frame = config.frame
    p = np.asarray(points, np.float64)
    off_world = np.asarray(ngp_snapshot.ngp_offset(frame), np.float64)
    q = (p * frame.scale + off_world)[:, (1, 2, 0)]
    a = frame.aabb_scale
    u = np.clip((q - (0.5 - a / 2.0)) / a, 0.0, 1.0)
    table = np.asarray(params["hash"], np.float64)
    scales, res = grid.level_scales(), grid.level_resolutions()
    sizes, dense, offsets = grid.level_table_sizes(), grid.level_is_dense(), grid.level_offsets()
    feats = []
    for level in range(grid.n_levels):
        pos = u * scales[level] + 0.5
        cell = np.floor(pos)
        frac = pos - cell
        base = cell.astype(np.int64)
        acc = np.zeros((len(p), grid.n_features))
        for corner in range(8):
            bits = np.array([(corner >> 0) & 1, (corner >> 1) & 1, (corner >> 2) & 1])
            v = (base + bits).astype(np.uint64)
            if dense[level]:
                idx = (v[:, 0] + v[:, 1] * np.uint64(res[level]) + v[:, 2] * np.uint64(res[level] ** 2))
            else:
                mask = np.uint64(0xFFFFFFFF)
                idx = ((v[:, 0] * np.uint64(hashgrid.HASH_PRIMES[0])) & mask) ^ \
                      ((v[:, 1] * np.uint64(hashgrid.HASH_PRIMES[1])) & mask) ^ \
                      ((v[:, 2] * np.uint64(hashgrid.HASH_PRIMES[2])) & mask)
            idx = (idx & np.uint64(0xFFFFFFFF)) % np.uint64(sizes[level]) + np.uint64(offsets[level])
            w = np.prod(np.where(bits == 1, frac, 1.0 - frac), axis=1)
            acc += w[:, None] * table[idx.astype(np.int64)]
        feats.append(acc)
    h = np.concatenate(feats, axis=1)
    for w in params["density"][:-1]:
        h = np.maximum(h @ np.asarray(w, np.float64), 0.0)
    return (h @ np.asarray(params["density"][-1], np.float64))[:, 0]


def make_field(aabb_scale: int, roughness: str, seed: int):
    import jax

    b = math.exp(math.log(2048.0 * aabb_scale / 16) / 15)
    grid = hashgrid.HashGridConfig(16, 2, 19, 16, b)
    config = field_lib.FieldConfig(grid, ngp_snapshot.frame_from_ngp(SCALE, OFFSET, aabb_scale), width=64)
    params = field_lib.init_field(jax.random.PRNGKey(seed), config)
    params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float16).astype(np.float32), params)
    rng = np.random.default_rng(seed)
    if roughness == "rough":
        table = rng.normal(0.0, 0.1, size=(grid.n_entries, 2))
    else:  # a smooth function of each entry's vertex position (dense levels) / its index (hashed)
        table = np.zeros((grid.n_entries, 2))
        for level, (r, t, o) in enumerate(zip(grid.level_resolutions(), grid.level_table_sizes(),
                                              grid.level_offsets())):
            idx = np.arange(t)
            x, y, z = idx % r, (idx // r) % r, idx // (r * r)
            phase = 2 * np.pi * np.stack([x, y, z], 1) / max(r, 2)
            table[o:o + t, 0] = 0.3 * np.sin(phase).sum(1) / (1 + level)
            table[o:o + t, 1] = 0.3 * np.cos(phase).sum(1) / (1 + level)
    params["hash"] = table.astype(np.float16).astype(np.float32)
    return config, params


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="experiments/results/ngp_precision.json")
    args = parser.parse_args(argv)
    import jax
    import jax.numpy as jnp

    geometry = jax.jit(lambda p, c, x: field_lib.geometry(p, c, x)[1][..., 0], static_argnums=1)
    rows = []
    print(f"{'aabb_scale':>10} {'table':>7} {'region':>7} {'max |dlog sigma|':>17} {'mean':>10} {'p99':>10}"
          f" {'rel max':>9} {'finest cells':>13}")
    for a in AABB_SCALES:
        for roughness in ("rough", "smooth"):
            config, params = make_field(a, roughness, args.seed)
            rng = np.random.default_rng(args.seed + a)
            for region in ("scene", "cube"):
                half = 0.5 if region == "scene" else a / 2.0
                q = rng.uniform(0.5 - half, 0.5 + half, size=(args.points, 3)) * (1 - 1e-6)
                world = config.frame.field_to_world(q)  # float64 world metres
                ours = np.asarray(geometry(params, config, jnp.asarray(world, jnp.float32)), np.float64)
                # The float64 path starts from the same float32-rounded world points.
                ref = reference_log_density(params, config, np.asarray(world, np.float32).astype(np.float64))
                err = np.abs(ours - ref)
                row = {"aabb_scale": a, "table": roughness, "region": region, "max_abs": float(err.max()),
                       "mean_abs": float(err.mean()), "p99_abs": float(np.quantile(err, 0.99)),
                       "finest_cells_per_side": float(config.grid.level_scales()[-1]),
                       "log_density_std": float(ref.std()), "relative_max": float(err.max() / ref.std())}
                rows.append(row)
                print(f"{a:>10} {roughness:>7} {region:>7} {row['max_abs']:>17.3e} {row['mean_abs']:>10.3e}"
                      f" {row['p99_abs']:>10.3e} {row['relative_max']:>9.2e}"
                      f" {row['finest_cells_per_side']:>13.0f}")
    files.write_json(args.out, {"points": args.points, "seed": args.seed, "scale": SCALE, "offset": OFFSET,
                                "rows": rows, "note": __doc__.split("\n\n")[2]})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
