"""`nerfrpn data ...`: make the synthetic dataset, validate a dataset on disk, merge datasets.

  nerfrpn data synth --out OUT --num-scenes N --seed S --max-res R [--images] [--preview] [--corrupt SPEC]
  nerfrpn data validate --root DIR --split-file F [--density MODE]
  nerfrpn data merge --out OUT --source DIR[,prefix=P][,split=S][,repeat=K] [--source ...] [--copy]
  nerfrpn data build --out ROOT --num-scenes N --seed S [--max-res R]   (registered by nerf/cli.py)

Heavy imports (numpy, jax, trimesh) happen inside the run functions.
"""

from __future__ import annotations

import argparse
import json
import sys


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
    )
    synth.add_argument("--out", required=True, help="output directory")
    synth.add_argument("--num-scenes", type=int, required=True, help="number of rooms")
    synth.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    synth.add_argument(
        "--max-res", type=int, default=64, help="voxels along each grid's longest side (default 64)"
    )
    synth.add_argument("--images", action="store_true", help="also render posed images for NeRF fitting")
    synth.add_argument("--preview", action="store_true", help="also write a preview PNG per scene")
    synth.add_argument(
        "--corrupt", nargs="?", const="nerf", default=None, metavar="SPEC",
        help="NeRF-like corruption of the grids: 'nerf' (default when the flag has no value), 'none', "
             "or name=value pairs such as 'blur=1.0,floaters=20,hollow=2,noise=0.03'",
    )
    synth.add_argument("--views-general", type=int, default=100, help="general views per room (default 100)")
    synth.add_argument(
        "--views-per-object", type=int, default=4, help="close-up views per object (default 4)"
    )
    synth.add_argument(
        "--image-size", type=int, default=128, help="image width = height in pixels (default 128)"
    )
    synth.add_argument(
        "--fov", type=float, default=70.0, help="horizontal field of view in degrees (default 70)"
    )
    synth.add_argument(
        "--test-every", type=int, default=8, help="hold out every n-th general view (default 8; 0: none)"
    )
    synth.add_argument("--no-depth", action="store_true", help="do not write depth PNGs")
    synth.add_argument(
        "--workers", type=int, default=1, help="worker processes (default 1; output is identical)"
    )
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=run_synth)

    validate = sub.add_parser(
        "validate",
        help="check a dataset in the released layout",
        description="Load every scene of a split and check shapes, boxes and densities; exit 1 on bad data.",
    )
    validate.add_argument("--root", required=True, help="dataset directory (features/, obb/, ...)")
    validate.add_argument(
        "--split-file", required=True, help="split .npz (train_scenes, val_scenes, test_scenes)"
    )
    validate.add_argument(
        "--density",
        default=None,
        help="density convention (alpha, ngp_exp, relu, sigma); default: as recorded",
    )
    validate.add_argument("--json", action="store_true", help="print the full summary as JSON")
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
    )
    merge.add_argument("--out", required=True, help="output directory (new or empty)")
    merge.add_argument(
        "--source", action="append", required=True, metavar="DIR[,key=value...]",
        help="a dataset; keys: prefix=P (name prefix), split_file=F, split=train|val|test (all its "
             "scenes go there, no split file needed), repeat=K (train scenes listed K times)",
    )
    merge.add_argument("--copy", action="store_true", help="copy files instead of symbolic links")
    merge.set_defaults(func=run_merge)


def run_synth(args: argparse.Namespace) -> int:
    from nerfrpn_jax.data.synth.corruption import parse_corruption
    from nerfrpn_jax.data.synth.generate import SynthConfig, generate_dataset
    from nerfrpn_jax.data.synth.transforms import ViewConfig

    try:
        parse_corruption(args.corrupt)
        views = ViewConfig(
            general=args.views_general, per_object=args.views_per_object, size=args.image_size,
            fov_x=args.fov, test_every=args.test_every, depth=not args.no_depth,
        )
        config = SynthConfig(
            num_scenes=args.num_scenes, seed=args.seed, max_res=args.max_res, images=args.images,
            preview=args.preview, corrupt=args.corrupt, views=views,
        )
    except ValueError as e:
        print(f"nerfrpn data synth: {e}", file=sys.stderr)
        return 2
    meta = generate_dataset(args.out, config, workers=args.workers, progress=not args.quiet)
    seconds = [s["grid_seconds"] for s in meta["scenes"]]
    n = len(meta["scenes"])
    print(
        f"wrote {n} scenes ({meta['n_boxes']} boxes, {meta['n_boxes'] / n:.1f} per scene, "
        f"{len(meta['category_counts'])} categories) to {args.out}; split {meta['split_sizes']}; "
        f"median grid time {sorted(seconds)[n // 2]:.2f} s"
    )
    return 0


def run_validate(args: argparse.Namespace) -> int:
    from nerfrpn_jax.data.layout import DatasetError
    from nerfrpn_jax.data.validate import validate_dataset

    try:
        summary = validate_dataset(args.root, args.split_file, density=args.density, progress=not args.quiet)
    except (DatasetError, ValueError) as e:
        print(f"nerfrpn data validate: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, indent=1, default=str))
    else:
        print(f"root {summary['root']}, split {summary['split_file']}")
        print(f"scenes per split {summary['scenes']}, loaded {summary.get('loaded', 0)}")
        print(f"boxes {summary['n_boxes']} ({summary.get('boxes_per_scene', 0):.1f} per scene)")
        print(f"resolutions {summary['resolutions']}, density modes {summary['density_modes']}")
        for key in ("mean_alpha", "occupied_fraction"):
            if key in summary:
                print(f"{key} {summary[key]:.4f}")
        for name, message in summary["warnings"].items():
            print(f"warning: {name}: {message}")
    problems = []
    for split, names in summary["missing"].items():
        problems += [f"{split}: {n}: no features file" for n in names]
    problems += [f"{n}: in more than one split" for n in summary["duplicates"]]
    problems += [f"{n}: {message}" for n, message in summary["errors"].items()]
    if not summary.get("ok", not problems):
        for p in problems or ["dataset not ok (see the summary)"]:
            print(f"error: {p}", file=sys.stderr)
        return 1
    print("ok")
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from nerfrpn_jax.data.layout import DatasetError
    from nerfrpn_jax.data.merge import merge_datasets, parse_source

    try:
        summary = merge_datasets(args.out, [parse_source(s) for s in args.source], copy=args.copy)
    except (DatasetError, ValueError) as e:
        print(f"nerfrpn data merge: {e}", file=sys.stderr)
        return 1
    for source in summary["sources"]:
        print(f"{source['root']}: {source['scenes']} (train x{source['repeat']})")
    print(f"wrote {summary['split_file']}: scenes per split {summary['scenes']}")
    return 0
