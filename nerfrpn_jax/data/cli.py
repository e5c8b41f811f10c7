"""`nerfrpn data ...`: make the synthetic dataset, validate a dataset on disk, merge datasets.

  nerfrpn data synth --out OUT --num-scenes N --seed S --max-res R [--images] [--preview] [--corrupt SPEC]
      [--room-yaw SPEC] [--shell box|varied] [--yaw-mix walls|free|scattered]
  nerfrpn data validate --data-root DIR --split-file F [--density MODE] [--json]
  nerfrpn data merge --out OUT --source DIR[,prefix=P][,split=S][,repeat=K] [--source ...] [--copy]
  nerfrpn data build --out ROOT --num-scenes N --seed S [--max-res R] [--stop-after STAGE] [multi-process
                     flags]   (registered by nerf/cli.py)

`synth` and `merge` write their folder whole or not at all (staged beside it, then renamed),
and refuse a non-empty --out unless --overwrite (which replaces it entirely). `validate` exits 1
when it finds errors or an empty split. Heavy imports happen inside the run functions.
"""

from __future__ import annotations

import argparse
import json
import sys

from nerfrpn_jax import argtypes
from nerfrpn_jax.data.density import DENSITY_MODES

OVERWRITE_HELP = "replace a non-empty --out entirely (nothing of the old content is kept)"


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "data", help="make or check datasets", description="Make or check datasets."
    )
    sub = parser.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    sub.required = True
    # Groups above data add their subcommands here (`nerfrpn_jax.nerf.cli` adds `build`).
    parser.subcommands = sub

    synth = sub.add_parser(
        "synth",
        help="generate procedural furnished rooms in the released layout",
        description=(
            "Generate procedural indoor rooms: oracle grids (density convention 'alpha') with "
            "yaw-oriented boxes in voxels under OUT/features, obb, aabb, labels and a split file "
            "OUT/synth_split.npz; with --images posed RGB/depth images and transforms.json "
            "under OUT/nerf/<scene>/; with --preview OUT/preview/<scene>.png."
        ),
        epilog="example:\n  nerfrpn data synth --out data/synth --num-scenes 8 --seed 0 --max-res 64 --images",
    )
    synth.add_argument("--out", required=True, help="output directory (new or empty, see --overwrite)")
    synth.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    synth.add_argument("--num-scenes", type=argtypes.positive_int, required=True, help="number of rooms")
    synth.add_argument("--seed", type=argtypes.count, default=0, help="dataset seed (default 0)")
    synth.add_argument(
        "--max-res", type=argtypes.int_range(16, 1024), default=64,
        help="voxels along each grid's longest side (default 64)"
    )
    synth.add_argument("--images", action="store_true", help="also render posed images for NeRF fitting")
    synth.add_argument("--preview", action="store_true", help="also write a preview PNG per scene")
    synth.add_argument(
        "--corrupt", nargs="?", const="nerf", default=None, metavar="SPEC",
        help="NeRF-like corruption of the grids: 'nerf' (default when the flag has no value), 'none', "
             "or name=value pairs such as 'blur=1.0,floaters=20,hollow=2,noise=0.03'",
    )
    synth.add_argument(
        "--room-yaw", default="none", metavar="SPEC",
        help="how each room stands in the grid: 'none' (walls along the grid axes, default), "
             "'uniform' (a yaw per room in [-45, 45) degrees) or a fixed angle in degrees",
    )
    synth.add_argument(
        "--shell", default="box", metavar="{box,varied}",  # checked by SynthConfig
        help="the room shell: 'box' (four plain walls, default) or 'varied' (a filled corner that makes "
             "the room L-shaped, pillars; never labelled)",
    )
    synth.add_argument(
        "--yaw-mix", default="walls", metavar="{walls,free,scattered}",
        help="objects stood freely in the room (tables, sofas, ottomans, ...): 'walls' (along the walls half of "
             "the time, default), 'free' (a uniform yaw each) or 'scattered' (every object, wall furniture too, "
             "stood freely at a uniform yaw)",
    )
    synth.add_argument("--views-general", type=argtypes.positive_int, default=100, help="general views per room (default 100)")
    synth.add_argument(
        "--views-per-object", type=argtypes.count, default=4, help="close-up views per object (default 4)"
    )
    synth.add_argument(
        "--image-size", type=argtypes.int_range(8, 4096), default=128, help="image width = height in pixels (default 128)"
    )
    synth.add_argument(
        "--fov", type=argtypes.float_range(1.0, 179.0), default=70.0, help="horizontal field of view in degrees (default 70)"
    )
    synth.add_argument(
        "--holdout-every", "--test-every", dest="test_every", type=argtypes.count, default=8,
        help="hold out every n-th general view (default 8; 0: none)"
    )
    synth.add_argument("--no-depth", action="store_true", help="do not write depth PNGs")
    synth.add_argument(
        "--workers", type=argtypes.positive_int, default=1, help="worker processes (default 1; output is identical)"
    )
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=run_synth)

    validate = sub.add_parser(
        "validate",
        help="check a dataset in the released layout",
        description="Load every scene of a split and check shapes, boxes and densities; exit 1 when "
                    "it finds errors or a split with no scenes.",
        epilog="example:\n  nerfrpn data validate --data-root data/synth --split-file synth_split.npz",
    )
    validate.add_argument("--data-root", "--root", dest="data_root", required=True,
                          help="dataset directory (features/, obb/, ...)")
    validate.add_argument(
        "--split-file", required=True, help="split .npz (train_scenes, val_scenes, test_scenes)"
    )
    validate.add_argument("--density", default=None, choices=DENSITY_MODES,
                          help="density convention; default: as recorded")
    validate.add_argument("--json", action="store_true", help="print the full summary as JSON (only JSON)")
    validate.add_argument("--quiet", action="store_true", help="no progress bar")
    validate.set_defaults(func=run_validate)

    merge = sub.add_parser(
        "merge",
        help="merge datasets into one root with one split file",
        description=(
            "Link (or copy) the scenes of several datasets in the released layout into OUT under "
            "prefixed names and write OUT/merged_split.npz; a source's repeat=K lists its train "
            "scenes K times (oversampling)."
        ),
        epilog="example:\n  nerfrpn data merge --out data/mixed --source data/synth,prefix=o_ "
               "--source data/nerf_sampled,prefix=n_,repeat=4",
    )
    merge.add_argument("--out", required=True, help="output directory (new or empty, see --overwrite)")
    merge.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    merge.add_argument(
        "--source", action="append", required=True, metavar="DIR[,key=value...]",
        help="a dataset; keys: prefix=P (name prefix), split_file=F, split=train|val|test (all its "
             "scenes go there, no split file needed), repeat=K (train scenes listed K times)",
    )
    merge.add_argument("--copy", action="store_true", help="copy files instead of symbolic links")
    merge.set_defaults(func=run_merge)


def run_synth(args: argparse.Namespace) -> int:
    from nerfrpn_jax import files
    from nerfrpn_jax.data.synth.corruption import parse_corruption
    from nerfrpn_jax.data.synth.generate import SynthConfig, generate_dataset
    from nerfrpn_jax.data.synth.transforms import ViewConfig
    from nerfrpn_jax.errors import InputError

    try:
        parse_corruption(args.corrupt)
        views = ViewConfig(
            general=args.views_general, per_object=args.views_per_object, size=args.image_size,
            fov_x=args.fov, test_every=args.test_every, depth=not args.no_depth,
        )
        config = SynthConfig(
            num_scenes=args.num_scenes, seed=args.seed, max_res=args.max_res, images=args.images,
            preview=args.preview, corrupt=args.corrupt, room_yaw=args.room_yaw, shell=args.shell,
            yaw_mix=args.yaw_mix, views=views,
        )
    except ValueError as e:
        raise InputError(str(e)) from e
    with files.staged_dir(args.out, overwrite=args.overwrite) as staging:
        meta = generate_dataset(staging, config, workers=args.workers, progress=not args.quiet)
    seconds = [s["grid_seconds"] for s in meta["scenes"]]
    n = len(meta["scenes"])
    print(
        f"wrote {n} scenes ({meta['n_boxes']} boxes, {meta['n_boxes'] / n:.1f} per scene, "
        f"{len(meta['category_counts'])} categories) to {args.out}; split {meta['split_sizes']}; "
        f"median grid time {sorted(seconds)[n // 2]:.2f} s"
    )
    return 0


def validation_problems(summary: dict) -> list[str]:
    """The errors of a `validate_dataset` summary, one line each (a split file listing no
    scene at all is one; a single empty split is only a warning)."""
    problems = []
    for split, names in summary["missing"].items():
        problems += [f"{split}: {n}: no features file" for n in names]
    problems += [f"{n}: in more than one split" for n in summary["duplicates"]]
    problems += [f"{n}: {message}" for n, message in summary["errors"].items()]
    if not sum(summary["scenes"].values()):
        problems.append(f"{summary['split_file']}: lists no scenes in any split")
    return problems


def run_validate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from nerfrpn_jax.data.layout import MissingFileError
    from nerfrpn_jax.data.validate import validate_dataset
    from nerfrpn_jax.files import json_value

    if not Path(args.data_root).is_dir():
        raise MissingFileError(f"--data-root {args.data_root}: no such folder")
    summary = validate_dataset(args.data_root, args.split_file, density=args.density, progress=not args.quiet)
    problems = validation_problems(summary)
    if args.json:
        print(json.dumps(json_value({**summary, "problems": problems}), indent=1, default=str, allow_nan=False))
        return 1 if problems else 0
    print(f"root {summary['root']}, split {summary['split_file']}")
    print(f"scenes per split {summary['scenes']}, loaded {summary.get('loaded', 0)}")
    print(f"boxes {summary['n_boxes']} ({summary.get('boxes_per_scene', 0):.1f} per scene)")
    print(f"resolutions {summary['resolutions']}, density modes {summary['density_modes']}")
    for key in ("mean_alpha", "occupied_fraction"):
        if key in summary:
            print(f"{key} {summary[key]:.4f}")
    for name, message in summary["warnings"].items():
        print(f"warning: {name}: {message}")
    for split, count in summary["scenes"].items():
        if not count and sum(summary["scenes"].values()):
            print(f"warning: split {split} has no scenes")
    if problems:
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        print(f"not ok: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print("ok")
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from nerfrpn_jax import files
    from nerfrpn_jax.data.merge import merge_datasets, parse_source

    sources = [parse_source(s) for s in args.source]
    files.check_output_dir(args.out, overwrite=args.overwrite)
    with files.staged_dir(args.out, overwrite=args.overwrite) as staging:
        summary = merge_datasets(staging, sources, copy=args.copy)
    for source in summary["sources"]:
        print(f"{source['root']}: {source['scenes']} (train x{source['repeat']})")
    split_file = summary["split_file"].replace(str(staging), str(args.out))
    print(f"wrote {split_file}: scenes per split {summary['scenes']}")
    return 0
