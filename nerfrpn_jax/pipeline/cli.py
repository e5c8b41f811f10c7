"""`nerfrpn edit`: remove detected objects from a NeRF without retraining.

  nerfrpn edit (--nerf-run RUN_DIR | --ngp SNAPSHOT [--capture SCENE_DIR])
               --proposals proposals.json (--remove ID[,ID...] | --score-above S) --out EDITED
               [--margin M] [--views N] [--no-snapshot]

Writes EDITED/ as a run folder every `nerfrpn nerf` command accepts (the field records the
removed boxes), EDITED/field.ingp (instant-ngp snapshot), EDITED/before_after.png and
EDITED/edit.json (`nerfrpn_jax.pipeline.edit`). Bad input: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import sys


def _ids(text: str) -> list[int]:
    try:
        ids = [int(t) for t in text.split(",") if t.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated proposal IDs, found {text!r}") from e
    if not ids:
        raise argparse.ArgumentTypeError("expected at least one proposal ID")
    return ids


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "edit", help="remove proposals' objects from a NeRF (density set to zero in their boxes)",
        description="Zero the density of a NeRF inside chosen proposal boxes (world metres, yaw-oriented, "
                    "grown by --margin) without retraining. Writes OUT as a run folder every `nerfrpn nerf` "
                    "command accepts, OUT/field.ingp (instant-ngp snapshot; there the edit is in the density "
                    "grid), OUT/before_after.png (RGB and depth of a few cameras before and after) and "
                    "OUT/edit.json.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--nerf-run", metavar="RUN_DIR",
                     help="a run folder of `nerfrpn nerf fit` (or of `edit`)")
    src.add_argument("--ngp", metavar="SNAPSHOT", help="an instant-ngp snapshot (.msgpack or .ingp)")
    p.add_argument("--capture", metavar="SCENE_DIR", default=None,
                   help="with --ngp: the capture (transforms.json) whose cameras the run folder keeps and "
                        "renders; default: 4 cameras on a ring around the field's cube")
    p.add_argument("--proposals", required=True, metavar="proposals.json", help="output of `nerfrpn detect`")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--remove", type=_ids, metavar="ID[,ID...]",
                       help="proposal IDs (their rank in the file)")
    which.add_argument("--score-above", type=float, metavar="S", help="every proposal with score > S")
    p.add_argument("--out", required=True, metavar="EDITED", help="output run folder")
    p.add_argument("--margin", type=float, default=None,
                   help="metres added on every side of each box (default 0.05)")
    p.add_argument("--views", type=int, default=3, help="cameras rendered before / after (default 3)")
    p.add_argument("--no-snapshot", action="store_true", help="do not write the instant-ngp snapshot")
    p.set_defaults(func=run_edit)


def run_edit(args: argparse.Namespace) -> int:
    from pathlib import Path

    from nerfrpn_jax.pipeline import edit

    try:
        margin = edit.DEFAULT_MARGIN if args.margin is None else float(args.margin)
        if args.views < 1:
            raise ValueError(f"--views must be >= 1, found {args.views}")
        if args.capture and args.nerf_run:
            raise ValueError("--capture goes with --ngp (a run folder has its cameras)")
        boxes, scores = edit.read_proposals(args.proposals)
        ids = edit.choose(scores, remove=args.remove, score_above=args.score_above)
        if args.nerf_run:
            source = edit.source_from_run(args.nerf_run)
        elif args.capture:
            from nerfrpn_jax.nerf import rays

            cameras = rays.read_scene(args.capture, holdout_every=0).all_cameras
            source = edit.source_from_ngp(args.ngp, cameras, args.capture)
        else:
            source = edit.source_from_ngp(args.ngp)
        if Path(args.out).resolve() == Path(args.nerf_run or args.ngp).resolve():
            raise ValueError(f"--out {args.out} is the input; write the edited field elsewhere")
        result = edit.edit_field(source, boxes[ids], args.out, margin=margin, views=args.views,
                                 removed_ids=ids, snapshot=not args.no_snapshot)
    except (ValueError, FileNotFoundError) as e:
        print(f"nerfrpn edit: error: {e}", file=sys.stderr)
        return 2
    record = result.record
    print(f"removed {len(ids)} box(es) {list(map(int, ids))} (margin {margin} m) from {record['source']}; "
          "wrote "
          f"{args.out} (run folder), " + (f"{record['snapshot']}, " if "snapshot" in record else "")
          + f"{record['picture']} ({len(record['rendered_views'])} views), {edit.EDIT_FILE}")
    return 0
