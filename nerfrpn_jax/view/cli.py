"""`nerfrpn view`: a grid with its boxes and cameras in 3D, served to the browser by viser.

  nerfrpn view --features F.npz [--density MODE] [--gt] [--proposals proposals.json | --checkpoint CKPT]
               [--nerf-run RUN_DIR] [--host 127.0.0.1] [--port 8080]
               [--export scene.html] [--screenshot view.png]

Serves until Ctrl-C; with --export and/or --screenshot it writes those files and exits.
Heavy imports (viser, jax) happen inside `run_view`.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="look at a grid, its boxes and its cameras in 3D in the browser",
        description="Serve a local web page (viser) with the grid's occupied voxels as points in their RGB "
                    "(alpha-threshold slider), the ground-truth boxes of a dataset scene (--gt), proposals "
                    "(--proposals from `nerfrpn detect`, or --checkpoint to detect now; score and top-k "
                    "sliders, colour by score, category labels when known), the cameras of a NeRF run "
                    "(--nerf-run), and the numbers of a box on a click. World metres, z up.",
    )
    p.add_argument("--features", required=True, metavar="FEATURES.npz",
                   help="a grid in the released features layout (e.g. ROOT/features/NAME.npz, or the "
                        "sampled_features.npz of `nerfrpn detect --nerf-run`)")
    p.add_argument("--density", default=None,
                   help="density convention of --features: alpha, ngp_exp (3D-FRONT), relu (ScanNet), sigma; "
                        "default as recorded")
    p.add_argument("--gt", action="store_true",
                   help="show the ground truth: ROOT/obb/NAME.npy (+ labels/NAME.json) next to "
                        "ROOT/features/NAME.npz")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--proposals", metavar="proposals.json", default=None,
                     help="proposals written by `nerfrpn detect` on this grid")
    src.add_argument("--checkpoint", metavar="CKPT", default=None,
                     help="detect now with this training workdir or step folder "
                          "('shipped': the shipped model)")
    p.add_argument("--nerf-run", metavar="RUN_DIR", default=None,
                   help="a `nerfrpn nerf fit` run folder: show its training and held-out camera frusta")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; 0.0.0.0: all)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one when busy)")
    p.add_argument("--alpha-threshold", type=float, default=0.5,
                   help="initial alpha slider value (default 0.5)")
    p.add_argument("--top-k", type=int, default=20, help="proposals shown at first (default 20)")
    p.add_argument("--max-proposals", type=int, default=200, help="best proposals loaded (default 200)")
    p.add_argument("--max-points", type=int, default=300_000,
                   help="at most this many voxels (default 300000)")
    p.add_argument("--export", metavar="scene.html", default=None,
                   help="write viser's standalone HTML page of the scene (3D only, no sliders) and exit")
    p.add_argument("--screenshot", metavar="view.png", default=None,
                   help="write a picture of the page from headless Chromium and exit")
    p.set_defaults(func=run_view)


def _fail(error: Exception) -> int:
    print(f"nerfrpn view: error: {error}", file=sys.stderr)
    return 2


def run_view(args: argparse.Namespace) -> int:
    from nerfrpn_jax import files
    from nerfrpn_jax.view import browser, scene

    if not 0.0 <= args.alpha_threshold < 1.0:
        return _fail(ValueError(f"--alpha-threshold must lie in [0, 1), found {args.alpha_threshold}"))
    for name in ("top_k", "max_proposals", "max_points"):
        if getattr(args, name) < 1:
            return _fail(ValueError(f"--{name.replace('_', '-')} must be >= 1, found {getattr(args, name)}"))
    once = bool(args.export or args.screenshot)
    try:
        viewer = scene.show(args.features, density=args.density, gt=args.gt, proposals=args.proposals,
                            checkpoint=args.checkpoint, nerf_run=args.nerf_run, host=args.host,
                            port=0 if once else args.port, alpha_threshold=args.alpha_threshold,
                            top_k=args.top_k, max_points=args.max_points, max_proposals=args.max_proposals,
                            verbose=not once)
    except (ValueError, FileNotFoundError, OSError) as e:
        return _fail(e)
    try:
        print(viewer.status.content)
        if once:
            if args.export:
                print(f"wrote {viewer.export_html(args.export)}")
            if args.screenshot:
                shot = browser.capture(viewer.url, wait_text=viewer.status_prefix)
                files.write_bytes(args.screenshot, shot.png)
                for m in shot.errors():
                    print(f"browser console error: {m.text}", file=sys.stderr)
                print(f"wrote {args.screenshot}")
            return 0
        print(f"serving {viewer.url} (Ctrl-C to stop)")
        try:
            viewer.server.sleep_forever()
        except KeyboardInterrupt:
            pass
        return 0
    except (browser.BrowserError, OSError) as e:
        return _fail(e)
    finally:
        viewer.stop()
