"""`nerfrpn nerf ...`: fit a field to posed images, render it, sample the detection grid,
import / export instant-ngp snapshots.

  nerfrpn nerf fit --data SCENE_DIR --out RUN_DIR [--steps N]
  nerfrpn nerf fit-many --data DIR --out RUNS [--scenes-per-step K] [--steps N]
                        [--sample-to DATASET_ROOT [--bbox-from ROOT]]
  nerfrpn nerf render --run RUN_DIR --out view.png [--frame K]
  nerfrpn nerf sample --run RUN_DIR --out FEATURES.npz [--max-res R] [--bbox-from FEATURES.npz]
  nerfrpn nerf import-ngp SNAPSHOT(.msgpack|.ingp) --out FEATURES.npz [--max-res R]
                          [--transforms CAPTURE/transforms.json]
  nerfrpn nerf export-ngp --run RUN_DIR --out SNAPSHOT(.ingp|.msgpack) [--padding 16|8]
                          [--transforms-out transforms.json]

This module also registers ``nerfrpn data build`` (`nerfrpn_jax.nerf.build_dataset`) under the
``data`` group: the pipeline fits fields, so its code sits above nerf, not in data.

Heavy imports (jax, the field code) happen inside the run functions.
"""

from __future__ import annotations

import json
import os

from nerfrpn_jax import argtypes
from nerfrpn_jax.errors import InputError, command


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "nerf", help="fit, render and sample radiance fields",
        description="Fit a hash-grid radiance field to posed images, render it, sample the "
                    "detection grid from it, and read/write instant-ngp snapshots.",
    )
    sub = parser.add_subparsers(dest="nerf_command", metavar="SUBCOMMAND")
    sub.required = True

    fit = sub.add_parser(
        "fit", help="fit a field to a transforms.json scene",
        description="Fit a field to SCENE_DIR/transforms.json (or transforms_train.json) and write "
                    "RUN_DIR (config, cameras, orbax checkpoints, metrics.json with held-out PSNR). "
                    "RUN_DIR is written whole when the fit ends (staged beside it until then).",
        epilog="example:\n  nerfrpn nerf fit --data data/synth/nerf/synth_00000 --out runs/nerf_00000 "
               "--steps 700",
    )
    fit.add_argument("--data", required=True, help="scene folder with transforms.json and images")
    fit.add_argument("--out", required=True, help="run folder to write (new or empty, see --overwrite)")
    fit.add_argument("--overwrite", action="store_true",
                     help="replace a non-empty --out entirely (its old checkpoints are removed)")
    fit.add_argument("--steps", type=argtypes.positive_int, default=None,
                     help="training steps (default from TrainConfig)")
    fit.add_argument("--batch-rays", type=argtypes.positive_int, default=None, help="rays per step")
    fit.add_argument("--samples-per-ray", type=argtypes.positive_int, default=None,
                     help="field evaluations per ray")
    fit.add_argument("--seed", type=argtypes.count, default=0, help="seed (default 0)")
    fit.add_argument("--holdout-every", type=argtypes.count, default=None,
                     help="hold out every n-th frame of a single transforms.json (0: none)")
    fit.add_argument("--no-depth", action="store_true", help="ignore depth files")
    fit.add_argument("--quiet", action="store_true", help="no progress bar")
    fit.set_defaults(func=command(run_fit))

    many = sub.add_parser(
        "fit-many", help="fit one field per scene folder, many scenes per step, resumably",
        description="Fit every scene folder of DIR (each with transforms.json) into RUNS/<scene> (the run "
                    "folder of `nerf fit`, written whole when the scene finishes), K scenes per device in "
                    "one vmapped step over all local devices (and processes: each takes its share). "
                    "A restart skips finished scenes and resumes the interrupted group from its last "
                    "checkpoint; RUNS/summary.json lists every scene. Scenes are grouped by the compiled "
                    "step's shape (hash grid from the image size, depth or not); view counts may differ.",
    )
    many.add_argument("--data", required=True, help="folder of scene folders")
    many.add_argument("--out", required=True, help="folder of run folders (RUNS)")
    many.add_argument("--scenes-per-step", type=int, default=4, help="scenes per device in one step (K)")
    many.add_argument("--steps", type=int, default=None, help="training steps (default from TrainConfig)")
    many.add_argument("--batch-rays", type=int, default=None, help="rays per step and scene")
    many.add_argument("--samples-per-ray", type=int, default=None, help="field evaluations per ray")
    many.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    many.add_argument("--holdout-every", type=int, default=None,
                      help="hold out every n-th frame of a single transforms.json (0: none)")
    many.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints")
    many.add_argument("--max-attempts", type=int, default=2,
                      help="fits of a diverging scene (seed, seed + 1, ...) before it is skipped")
    many.add_argument("--no-depth", action="store_true", help="ignore depth files")
    many.add_argument("--sample-to", default=None, metavar="DATASET_ROOT",
                      help="also sample each fitted scene's grid into this dataset (released layout)")
    many.add_argument("--bbox-from", default=None, metavar="ROOT",
                      help="dataset root whose scenes' box, resolution, boxes, labels and split to reuse")
    many.add_argument("--max-res", type=int, default=160,
                      help="voxels along the longest side when sampling without --bbox-from")
    many.add_argument("--quiet", action="store_true", help="no progress bar")
    from nerfrpn_jax import distributed

    distributed.add_flags(many)
    many.set_defaults(func=run_fit_many)

    rend = sub.add_parser(
        "render", help="render one camera of a run to a PNG",
        description="Render camera K (transforms.json frame order; default: the first held-out "
                    "frame) of a run; prints the PSNR when the ground-truth image is readable.",
    )
    rend.add_argument("--run", required=True, help="run folder")
    rend.add_argument("--out", required=True, help="output PNG")
    rend.add_argument("--frame", type=argtypes.count, default=None, help="frame index K")
    rend.add_argument("--depth-out", default=None, help="also write a depth PNG here")
    rend.set_defaults(func=command(run_render))

    samp = sub.add_parser(
        "sample", help="sample the detection grid (released features npz layout)",
        description="Sample RGB (averaged over the training view directions) and alpha = "
                    "1 - exp(-sigma * delta) on voxel centres. With --bbox-from the grid reuses that "
                    "file's bbox_min/bbox_max/resolution (voxel for voxel) and its boxes. The file is "
                    "written with nerfrpn_jax.data.layout.save_scene: into ROOT/features/NAME.npz "
                    "(with ROOT/obb, ROOT/aabb) when --out is such a path, else to --out alone.",
    )
    samp.add_argument("--run", required=True, help="run folder")
    samp.add_argument("--out", required=True, help="output features .npz")
    _grid_args(samp)
    samp.add_argument("--max-dirs", type=argtypes.positive_int, default=32,
                      help="at most this many view directions (default 32)")
    samp.set_defaults(func=command(run_sample))

    imp = sub.add_parser(
        "import-ngp", help="sample the detection grid from an instant-ngp snapshot",
        description="Read an instant-ngp .msgpack/.ingp snapshot (hash grid + MLPs, fp16 params, "
                    "padding 16 or 8), map it back to the scene frame and sample it like `sample` "
                    "(RGB averaged over directions on a sphere). Default box: the occupied cells "
                    "of the snapshot's density grid, else its aabb cube.",
    )
    imp.add_argument("snapshot", nargs="?", default=None, help="instant-ngp snapshot (.msgpack or .ingp)")
    imp.add_argument("--ngp", default=None, metavar="SNAPSHOT",
                     help="the snapshot, as `detect --ngp` names it (instead of the positional)")
    imp.add_argument("--out", required=True, help="output features .npz")
    _grid_args(imp)
    imp.add_argument("--bbox-min", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                     help="world box to sample (metres, scene frame)")
    imp.add_argument("--bbox-max", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"))
    imp.add_argument("--max-dirs", "--n-dirs", dest="n_dirs", type=argtypes.positive_int, default=32,
                     help="directions on the sphere (default 32)")
    imp.add_argument("--transforms", default=None,
                     help="the capture's transforms.json (or its folder): its instant-ngp frame (scale, "
                          "offset, aabb_scale, aabb) must match the snapshot's; RGB is averaged over its "
                          "camera directions and its box (bbox_min/bbox_max or aabb) is the default box")
    imp.set_defaults(func=command(run_import))

    exp = sub.add_parser(
        "export-ngp", help="write a run's field as an instant-ngp snapshot",
        description="Write the field of a run in instant-ngp's snapshot layout (fp16 params, "
                    ".ingp = gzip, .msgpack = raw; the keys instant-ngp's load_snapshot reads, with the "
                    "run's training cameras in nerf.dataset).",
    )
    exp.add_argument("--run", required=True, help="run folder")
    exp.add_argument("--out", required=True, help="output .ingp or .msgpack")
    exp.add_argument("--padding", type=int, choices=(16, 8), default=16, help="MLP width padding (default 16)")
    exp.add_argument("--no-density-grid", action="store_true", help="omit the 128^3 density grid")
    exp.add_argument("--transforms-out", default=None,
                     help="also write a transforms.json of the run's training frames whose scale / offset / "
                          "aabb_scale are the field's, so instant-ngp loading it with the snapshot agrees")
    exp.set_defaults(func=command(run_export))


    data = subparsers.choices.get("data")
    if data is not None and getattr(data, "subcommands", None) is not None:
        _register_build(data.subcommands)


def _register_build(sub) -> None:
    # A light import: build_dataset imports jax only when it runs.
    from nerfrpn_jax.nerf.build_dataset import STOP_AFTER

    build = sub.add_parser(
        "build", help="make a NeRF-sampled dataset from nothing: synth, fit-many, sample, merge",
        description="Generate rooms with renders (ROOT/synth, as `data synth --images`), fit one field per "
                    "room (ROOT/runs, as `nerf fit-many`), sample each field on its oracle grid "
                    "(ROOT/nerf, as `--sample-to ... --bbox-from ROOT/synth`), and merge oracle and NeRF "
                    "grids (ROOT/merged, as `data merge`). Resumable: a finished stage is skipped, "
                    "fitting resumes per scene. With several processes (the flags of `nerfrpn train`) "
                    "process 0 makes the rooms and merges, every process fits its share of the rooms.",
    )
    build.add_argument("--out", required=True, help="dataset root (ROOT)")
    build.add_argument("--num-scenes", type=int, required=True, help="number of rooms")
    build.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    build.add_argument("--max-res", type=int, default=64, help="voxels along each grid's longest side")
    build.add_argument("--room-yaw", default="none", metavar="SPEC",
                       help="how each room stands in the grid, as `data synth --room-yaw` (default none)")
    # --shell and --yaw-mix are checked by SynthConfig (one line, exit 2)
    build.add_argument("--shell", default="box", metavar="{box,varied}",
                       help="the room shell, as `data synth --shell` (default box)")
    build.add_argument("--yaw-mix", default="walls", metavar="{walls,free,scattered}",
                       help="yaws of the objects stood freely, as `data synth --yaw-mix` (default walls)")
    build.add_argument("--steps", type=int, default=None, help="NeRF training steps (default: TrainConfig's)")
    build.add_argument("--scenes-per-step", type=int, default=4, help="scenes per device in one step (K)")
    build.add_argument("--image-size", type=int, default=128, help="render width = height in pixels")
    build.add_argument("--views-general", type=int, default=100, help="general views per room")
    build.add_argument("--views-per-object", type=int, default=4, help="close-up views per object")
    build.add_argument("--stop-after", choices=STOP_AFTER, default=None,
                       help="end after this stage (a later run without it goes on from there)")
    build.add_argument("--quiet", action="store_true", help="no progress bars")
    from nerfrpn_jax import distributed

    distributed.add_flags(build)
    build.set_defaults(func=run_build)



def _grid_args(p) -> None:
    p.add_argument("--max-res", type=argtypes.int_range(8, 2048), default=160,
                   help="voxels along the longest side (default 160)")
    p.add_argument("--bbox-from", default=None, help="features .npz whose bbox_min/bbox_max/resolution to reuse")
    p.add_argument("--enlarge", type=argtypes.float_range(0.0, 1.0), default=None,
                   help="fraction of the box added on every side (default 0.02; not with --bbox-from)")
    p.add_argument("--delta", type=argtypes.positive_float, default=0.01, help="alpha = 1 - exp(-sigma * delta) (default 0.01)")
    p.add_argument("--density-out", choices=("alpha", "ngp_exp"), default="alpha",
                   help="store alpha (default) or the raw log density (mode ngp_exp)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------- commands


def run_fit(args) -> int:
    import dataclasses

    from nerfrpn_jax import files
    from nerfrpn_jax.nerf import fit, rays, run_folder
    from nerfrpn_jax.nerf.fit_config import DEFAULT_RENDER, TrainConfig

    config = TrainConfig(seed=args.seed)
    overrides = {"steps": args.steps, "batch_rays": args.batch_rays, "holdout_every": args.holdout_every}
    config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
    render_config = DEFAULT_RENDER
    if args.samples_per_ray:
        render_config = dataclasses.replace(render_config, n_samples=args.samples_per_ray)
    files.check_output_dir(args.out, overwrite=args.overwrite)
    scene = rays.read_scene(args.data, holdout_every=config.holdout_every, with_depth=not args.no_depth)
    with files.staged_dir(args.out, overwrite=args.overwrite) as staging:
        metrics = fit.fit(
            args.data, str(staging), config, render_config=render_config, progress=not args.quiet, scene=scene
        )
    print(json.dumps(metrics, indent=2))
    print(f"held-out PSNR {metrics['psnr_test']:.2f} dB over {len(metrics['psnr_test_views'])} "
          f"{metrics['eval_split']} views; wrote {os.path.join(args.out, run_folder.METRICS_FILE)}")
    return 0


def run_fit_many(args) -> int:
    import dataclasses

    _initialize_distributed(args)

    from nerfrpn_jax.nerf import fit_many
    from nerfrpn_jax.nerf.fit_config import DEFAULT_RENDER, TrainConfig

    config = TrainConfig(seed=args.seed)
    overrides = {"steps": args.steps, "batch_rays": args.batch_rays, "holdout_every": args.holdout_every,
                 "checkpoint_every": args.checkpoint_every}
    config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
    render_config = DEFAULT_RENDER
    if args.samples_per_ray:
        render_config = dataclasses.replace(render_config, n_samples=args.samples_per_ray)
    summary = fit_many.fit_many(
        args.data, args.out, config, scenes_per_step=args.scenes_per_step, render_config=render_config,
        with_depth=not args.no_depth, max_attempts=args.max_attempts, sample_to=args.sample_to,
        bbox_from=args.bbox_from, max_res=args.max_res, progress=not args.quiet,
    )
    here = len(summary["fitted_here"])
    line = f"fitted {here} scenes here in {summary['seconds']:.0f} s"
    if "status_counts" in summary:
        line += (f"; {summary['n_scenes']} scenes {summary['status_counts']}, mean held-out PSNR "
                 f"{summary['psnr_test_mean'] or float('nan'):.2f} dB; wrote "
                 f"{os.path.join(args.out, fit_many.SUMMARY_FILE)}")
    print(line)
    return 0 if summary.get("status_counts", {}).get("diverged", 0) == 0 else 3


def _initialize_distributed(args) -> None:
    """`nerfrpn_jax.distributed` from the flags (a bad setting: InputError, exit 2)."""
    from nerfrpn_jax import distributed
    from nerfrpn_jax.errors import InputError

    try:
        settings = distributed.settings_from_args(args)
    except ValueError as e:
        raise InputError(str(e)) from None
    distributed.initialize(settings)


def run_build(args) -> int:
    _initialize_distributed(args)
    from nerfrpn_jax.nerf import build_dataset

    summary = build_dataset.build_dataset(
        args.out, num_scenes=args.num_scenes, seed=args.seed, max_res=args.max_res, room_yaw=args.room_yaw,
        shell=args.shell, yaw_mix=args.yaw_mix, steps=args.steps,
        scenes_per_step=args.scenes_per_step, image_size=args.image_size, views_general=args.views_general,
        views_per_object=args.views_per_object, stop_after=args.stop_after, progress=not args.quiet,
    )
    if "merged" not in summary:
        print(f"stopped after {args.stop_after} in {args.out}; stages {summary['stages']}")
        return 0
    merged = summary["merged"]
    print(f"built {args.out}: {merged['scenes']} scenes per split in {merged['split_file']}; "
          f"stages {summary['stages']}")
    return 0


def run_render(args) -> int:
    import numpy as np

    from nerfrpn_jax import files
    from nerfrpn_jax.nerf import run_folder, views
    from nerfrpn_jax.nerf.images import write_depth_png, write_png

    files.check_output_file(args.out, suffixes=(".png",))
    if args.depth_out:
        files.check_output_file(args.depth_out, "--depth-out", suffixes=(".png",))
    run = run_folder.load_run(args.run)
    cameras, index, target = _frame(run, args.run, args.frame)
    rgb, depth = views.render_image(
        run.params, run.grid, cameras, index, run.field_config, run.render_config, run.train_config.background
    )
    write_png(args.out, rgb)
    message = f"wrote {args.out} ({cameras.width}x{cameras.height}, frame {args.frame if args.frame is not None else 'default'})"
    if target is not None:
        message += f"; PSNR {views.psnr(float(np.mean((np.clip(rgb, 0, 1) - target) ** 2))):.2f} dB"
    if args.depth_out:
        write_depth_png(args.depth_out, depth)
    print(message)
    return 0


def _frame(run, run_dir, frame):
    """(cameras, index, ground-truth image or None) of frame K of the run's scene."""
    import numpy as np

    from nerfrpn_jax.nerf import rays

    with open(os.path.join(run_dir, "cameras.json")) as f:
        cams = json.load(f)
    all_cams = rays.Cameras.from_dict(cams["all"])
    test_indices = cams.get("test_indices", [])
    if frame is None:
        frame = test_indices[0] if test_indices else 0
    if not 0 <= frame < len(all_cams):
        raise ValueError(f"--frame {frame}: the scene has frames 0..{len(all_cams) - 1}")
    target = None
    data = cams.get("data_dir")
    if data:
        path = rays._resolve_image(data, all_cams.names[frame])
        if path is not None:
            try:
                image = rays._read_image(path, f"frame {frame}", path)
                rgb = image[..., :3].astype(np.float32) / 255.0
                if image.shape[-1] == 4:
                    a = image[..., 3:].astype(np.float32) / 255.0
                    rgb = rgb * a + np.float32(run.train_config.background) * (1 - a)
                if rgb.shape[:2] == (all_cams.height, all_cams.width):
                    target = rgb
            except ValueError:
                target = None
    return all_cams, frame, target


def _grid_from(args, default_box):
    """The sampling GridFrame, and (boxes, categories) from --bbox-from when it has them."""
    from nerfrpn_jax.nerf import sampler

    boxes, categories = None, None
    if args.bbox_from:
        if args.enlarge is not None:
            raise ValueError("--enlarge cannot be combined with --bbox-from (the grid is reused as is)")
        grid, boxes, categories = _read_reference_grid(args.bbox_from)
        return grid, boxes, categories
    lo, hi = default_box
    enlarge = sampler.DEFAULT_ENLARGE if args.enlarge is None else args.enlarge
    return sampler.grid_for_box(lo, hi, args.max_res, enlarge), boxes, categories


def _read_reference_grid(path):
    """(GridFrame, boxes or None, categories or None) of a --bbox-from features file."""
    from nerfrpn_jax.data import layout

    grid = layout.read_grid_frame(path)
    where = layout.scene_location(path)
    if where is None or not layout.obb_path(*where).is_file():
        return grid, None, None
    boxes, categories = layout.load_ground_truth(*where, grid.resolution)
    return grid, boxes, categories


def _density_mode(args) -> str:
    """The layout density mode of what `sample_grid` stored for --density-out."""
    return "alpha" if args.density_out == "alpha" else "ngp_exp"


def run_sample(args) -> int:
    import numpy as np

    from nerfrpn_jax import files
    from nerfrpn_jax.nerf import run_folder, sampler
    from nerfrpn_jax.nerf.grid_export import write_features

    files.check_output_file(args.out, suffixes=(".npz",))
    run = run_folder.load_run(args.run)
    grid, boxes, categories = _grid_from(args, (run.bbox_min, run.bbox_max))
    directions = sampler.view_directions(run.train_cameras.forward, args.max_dirs)
    rgbsigma = sampler.sample_grid_chunked(
        run.params, run.field_config, grid, directions,
        density_out=args.density_out, delta=args.delta, progress=not args.quiet,
    )
    extra = {"scale": np.float64(run.field_config.frame.scale),
             "offset": np.asarray(run.field_config.frame.offset, np.float64),
             "delta": np.float64(args.delta)}
    path = write_features(args.out, rgbsigma, grid, _density_mode(args), boxes, categories, extra)
    _report_grid(path, rgbsigma, grid, args)
    return 0


def _report_grid(path, rgbsigma, grid, args) -> None:
    import numpy as np

    from nerfrpn_jax.data.density import density_to_alpha

    alpha = density_to_alpha(rgbsigma[..., 3], _density_mode(args))
    print(f"wrote {path}: grid {grid.resolution[0]}x{grid.resolution[1]}x{grid.resolution[2]}, "
          f"box {np.round(grid.bbox_min, 3).tolist()} .. {np.round(grid.bbox_max, 3).tolist()} m, "
          f"occupied (alpha > 0.5) {float((alpha > 0.5).mean()):.3f}")


def run_import(args) -> int:
    import numpy as np

    from nerfrpn_jax import files
    from nerfrpn_jax.nerf import ngp_snapshot, sampler
    from nerfrpn_jax.nerf.grid_export import occupied_box, write_features

    files.check_output_file(args.out, suffixes=(".npz",))
    if (args.snapshot is None) == (args.ngp is None):
        raise InputError("give the snapshot once: `nerf import-ngp SNAPSHOT` or `--ngp SNAPSHOT`")
    args.snapshot = args.snapshot or args.ngp
    snap = ngp_snapshot.import_snapshot(args.snapshot)
    print(f"{args.snapshot}: layout {snap.info['layout_matched']} (checked "
          f"{snap.info['layouts_checked']}), per_level_scale {snap.info['per_level_scale']:.6f} "
          f"({snap.info['per_level_scale_source']})")
    if (args.bbox_min is None) != (args.bbox_max is None):
        raise ValueError("--bbox-min and --bbox-max go together")
    capture_box, directions = None, sampler.sphere_directions(args.n_dirs)
    if args.transforms:
        capture_box, forward = _check_capture_frame(args.transforms, snap)
        directions = sampler.view_directions(forward, args.n_dirs)
    if args.bbox_min is not None:
        box = (np.asarray(args.bbox_min), np.asarray(args.bbox_max))
    else:
        box = capture_box if capture_box is not None else occupied_box(snap)
    grid, boxes, categories = _grid_from(args, box)
    rgbsigma = sampler.sample_grid_chunked(
        snap.params, snap.field_config, grid, directions,
        density_out=args.density_out, delta=args.delta, progress=not args.quiet,
    )
    frame = snap.field_config.frame
    extra = {"scale": np.float64(frame.scale), "offset": np.asarray(frame.offset, np.float64),
             "aabb_scale": np.float64(frame.aabb_scale), "delta": np.float64(args.delta)}
    path = write_features(args.out, rgbsigma, grid, _density_mode(args), boxes, categories, extra)
    _report_grid(path, rgbsigma, grid, args)
    return 0


def _check_capture_frame(path, snap):
    """(world box or None, (N, 3) camera forward directions) of the capture ``path``, after
    checking that instant-ngp gives it the snapshot's frame (else a ValueError naming both)."""
    import numpy as np

    from nerfrpn_jax.nerf import ngp_snapshot, rays

    if os.path.isdir(path):
        path = os.path.join(path, "transforms.json")
    meta = rays._load_json(path)
    capture, _ = ngp_snapshot.ngp_frame_from_transforms(meta, path)
    frame = snap.field_config.frame
    ours = (frame.scale, ngp_snapshot.ngp_offset(frame), frame.aabb_scale)
    theirs = (capture.scale, ngp_snapshot.ngp_offset(capture), capture.aabb_scale)
    # The snapshot stores the dataset frame as float32.
    if not np.allclose(np.r_[ours[0], ours[1], ours[2]], np.r_[theirs[0], theirs[1], theirs[2]],
                       rtol=1e-5, atol=1e-6):
        raise ValueError(
            f"{path}: instant-ngp places this capture at scale {theirs[0]:.6g}, offset "
            f"{np.round(theirs[1], 6).tolist()}, aabb_scale {theirs[2]:g}, the snapshot at scale "
            f"{ours[0]:.6g}, offset {np.round(ours[1], 6).tolist()}, aabb_scale {ours[2]:g}: not the "
            "capture it was trained on (or its json was edited)"
        )
    poses = np.stack([rays._pose(f, f"frame {i}", path) for i, f in enumerate(meta["frames"])])
    forward = -poses[:, :3, 2] / np.linalg.norm(poses[:, :3, 2], axis=1, keepdims=True)
    box = None
    if any(k in meta for k in ("bbox_min", "bbox_max", "aabb")):
        lo, hi, _ = rays.scene_box(meta, None, path)  # the cameras are only used without these keys
        box = (lo, hi)
    return box, forward


def run_export(args) -> int:
    from nerfrpn_jax import files
    from nerfrpn_jax.nerf import ngp_snapshot, run_folder

    files.check_output_file(args.out, suffixes=(".ingp", ".msgpack"))
    if args.transforms_out:
        files.check_output_file(args.transforms_out, "--transforms-out", suffixes=(".json",))
    run = run_folder.load_run(args.run)
    snap = ngp_snapshot.export_snapshot(
        args.out, run.params, run.field_config, padding=args.padding, density_grid=not args.no_density_grid,
        cameras=run.train_cameras, training_step=run.step,
    )
    frame = run.field_config.frame
    print(f"wrote {args.out}: n_params {snap['snapshot']['n_params']} (padding {args.padding}), "
          f"instant-ngp dataset scale {frame.scale:.6g}, offset {ngp_snapshot.ngp_offset(frame)} "
          f"(world order), aabb_scale {frame.aabb_scale:g}")
    if args.transforms_out:
        with open(os.path.join(args.run, run_folder.CAMERAS_FILE)) as f:
            data_dir = json.load(f).get("data_dir") or ""
        write_ngp_transforms(args.transforms_out, run.train_cameras, frame, data_dir)
        print(f"wrote {args.transforms_out}: {len(run.train_cameras)} frames in the snapshot's frame")
    return 0


def write_ngp_transforms(out, cams, frame, data_dir: str) -> None:
    """A transforms.json of ``cams`` for instant-ngp: per-frame intrinsics and lens keys as
    instant-ngp reads them (``read_focal_length`` / ``read_lens``), image paths (``data_dir``
    joined with the camera names) relative to ``out``'s folder, and ``scale`` / ``offset``
    (world order) / ``aabb_scale`` of the field's ``frame`` (instant-ngp keeps a loaded json's
    frame over the snapshot's)."""
    from nerfrpn_jax import files
    from nerfrpn_jax.nerf import ngp_snapshot

    folder = os.path.dirname(os.path.abspath(out))
    frames = []
    for i in range(len(cams)):
        entry = {"file_path": os.path.relpath(os.path.join(data_dir, cams.names[i]), folder),
                 "transform_matrix": cams.c2w[i].tolist(), "fl_x": float(cams.fx[i]),
                 "fl_y": float(cams.fy[i]), "cx": float(cams.cx[i]), "cy": float(cams.cy[i]),
                 "w": cams.width, "h": cams.height}
        entry.update(ngp_snapshot.lens_json(cams.models[i], cams.distortion[i], f"frame {i}"))
        frames.append(entry)
    files.write_json(out, {"scale": frame.scale, "offset": ngp_snapshot.ngp_offset(frame),
                           "aabb_scale": int(frame.aabb_scale), "frames": frames})
