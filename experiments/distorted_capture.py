"""A distorted real-style capture of a generated room: fit with its lens, and read as a pinhole.

    python experiments/distorted_capture.py [--seed 0] [--steps 600] [--work DIR]
        [--out experiments/results/distorted_capture.json]

1. Generate a room (`nerfrpn_jax.data.synth.generate_scene`) and render its pinhole capture
   (`write_nerf_scene`, 128 px, 70 degrees).
2. Make a distorted capture from it by remapping: every pixel of a 96 px OPENCV camera (same
   focal length, k1 = -0.25, k2 = 0.06, p1 = 0.001, p2 = -0.0008, principal point off centre)
   takes the pinhole image bilinearly at its undistorted position (`camera_models.undistort`,
   whose inversion tests/nerf/test_nerf_cameras.py checks against the forward model). The
   transforms.json is written the way nerfstudio's COLMAP converter writes one
   (``camera_model`` "OPENCV", ``k1 k2 p1 p2``, ``fl_x fl_y cx cy w h``, ``applied_transform``,
   extension-less ``file_path``s); no depth files (a real capture has none).
3. Fit it twice with the same settings: with its lens keys, and with them removed (the rays a
   pinhole reader would make: silently wrong). Held-out PSNR of each, each rendered through
   the cameras it was fitted with.

Writes a table to stdout and the JSON to --out. A fit already finished in --work with the same
number of steps is reused (the fits take ~20 min each on a loaded 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nerfrpn_jax import files  # noqa: E402
from nerfrpn_jax.nerf import camera_models  # noqa: E402

LENS = {"k1": -0.25, "k2": 0.06, "p1": 0.001, "p2": -0.0008}
SIZE = 96


def bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(H, W, C) image sampled at pixel coordinates (u along columns, v along rows; centres +0.5)."""
    h, w = image.shape[:2]
    x, y = np.clip(u - 0.5, 0, w - 1), np.clip(v - 0.5, 0, h - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), w - 2), np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x0 + 1])
            + fy * ((1 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]))


def make_distorted(src: str, dst: str) -> dict:
    from PIL import Image

    with open(os.path.join(src, "transforms.json")) as f:
        meta = json.load(f)
    fl, cx0, cy0 = meta["fl_x"], meta["cx"], meta["cy"]
    cx, cy = SIZE / 2 + 1.7, SIZE / 2 - 1.2
    coeffs = np.array([LENS["k1"], LENS["k2"], 0, 0, LENS["p1"], LENS["p2"]])
    u = np.arange(SIZE) + 0.5
    xy_d = np.stack(np.broadcast_arrays((u[None, :] - cx) / fl, (u[:, None] - cy) / fl), -1)
    d = camera_models.undistort("OPENCV", coeffs, xy_d, "distorted camera")
    src_u, src_v = fl * d[..., 0] / d[..., 2] + cx0, fl * d[..., 1] / d[..., 2] + cy0
    inside = (src_u >= 0.5) & (src_u <= meta["w"] - 0.5) & (src_v >= 0.5) & (src_v <= meta["h"] - 0.5)
    if not inside.all():
        raise RuntimeError("the distorted view reaches past the pinhole renders")
    os.makedirs(os.path.join(dst, "images"), exist_ok=True)
    frames = []
    for frame in meta["frames"]:
        image = np.asarray(Image.open(os.path.join(src, frame["file_path"])).convert("RGB"), np.float64)
        out = bilinear(image, src_u, src_v)
        stem = os.path.splitext(frame["file_path"])[0]
        pixels = np.clip(np.round(out), 0, 255).astype(np.uint8)
        files.save_png(os.path.join(dst, stem + ".png"), image=pixels)
        frames.append({"file_path": stem, "transform_matrix": frame["transform_matrix"]})
    distorted = {
        "camera_model": "OPENCV", "fl_x": fl, "fl_y": fl, "cx": cx, "cy": cy, "w": SIZE, "h": SIZE, **LENS,
        # nerfstudio's converter: COLMAP frame -> this file's frame (the poses are already in it).
        "applied_transform": [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]],
        "bbox_min": meta["bbox_min"], "bbox_max": meta["bbox_max"],
        "test_filenames": [os.path.splitext(n)[0] for n in meta["test_filenames"]],
        "frames": frames,
    }
    files.write_json(os.path.join(dst, "transforms.json"), distorted)
    return distorted


def fit(scene_dir: str, run_dir: str, steps: int, seed: int) -> dict:
    """Fits (or, with --work, reuses a finished fit of the same steps in ``run_dir``)."""
    from nerfrpn_jax import cli

    metrics_path = os.path.join(run_dir, "metrics.json")
    done = os.path.isfile(metrics_path) and json.load(open(metrics_path)).get("steps") == steps
    if not done:
        cli.main(["nerf", "fit", "--data", scene_dir, "--out", run_dir, "--steps", str(steps),
                  "--seed", str(seed), "--quiet"])
    with open(metrics_path) as f:
        metrics = json.load(f)
    return {"psnr_test_db": metrics["psnr_test"], "psnr_test_views": metrics["psnr_test_views"],
            "train_seconds": metrics["train_seconds"], "reused": done}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--general-views", type=int, default=48)
    parser.add_argument("--work", default=None)
    parser.add_argument("--out", default="experiments/results/distorted_capture.json")
    args = parser.parse_args(argv)
    from nerfrpn_jax.data.synth import generate_scene
    from nerfrpn_jax.data.synth.transforms import ViewConfig, write_nerf_scene

    work = args.work or tempfile.mkdtemp(prefix="distorted_capture_")
    pinhole_dir, distorted_dir, naive_dir = (
        os.path.join(work, n) for n in ("pinhole", "distorted", "as_pinhole"))
    if not os.path.isfile(os.path.join(pinhole_dir, "transforms.json")):
        scene = generate_scene(args.seed, 64)
        write_nerf_scene(scene, pinhole_dir, ViewConfig(general=args.general_views, per_object=1, size=128,
                                                        depth=False))
    meta = make_distorted(pinhole_dir, distorted_dir)
    # The same images and poses with the lens keys removed: a pinhole reader's rays.
    if os.path.exists(naive_dir):
        import shutil

        shutil.rmtree(naive_dir)
    os.makedirs(naive_dir)
    os.symlink(os.path.join(distorted_dir, "images"), os.path.join(naive_dir, "images"))
    naive = {k: v for k, v in meta.items() if k not in ("camera_model", *LENS)}
    files.write_json(os.path.join(naive_dir, "transforms.json"), naive)

    results = {}
    for name, scene_dir in (("with_lens", distorted_dir), ("read_as_pinhole", naive_dir)):
        results[name] = fit(scene_dir, os.path.join(work, "run_" + name), args.steps, args.seed)
    print(f"{'capture read':>18} {'held-out PSNR (dB)':>19} {'train seconds':>14}")
    for name, r in results.items():
        print(f"{name:>18} {r['psnr_test_db']:>19.2f} {r['train_seconds']:>14.0f}")
    files.write_json(args.out, {
        "seed": args.seed, "steps": args.steps, "image_size": SIZE,
        "lens": {"camera_model": "OPENCV", **LENS},
        "n_frames": len(meta["frames"]), "n_test": len(meta["test_filenames"]), "results": results,
        "gain_db": results["with_lens"]["psnr_test_db"] - results["read_as_pinhole"]["psnr_test_db"],
        "load_average": os.getloadavg(),
    })
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
