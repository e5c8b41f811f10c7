"""The `nerfrpn` command line.

Each command group lives in its own module that defines `register(subparsers)`; this file
only collects the groups that exist in the installed package. Group modules keep their heavy
imports (jax, trimesh, ...) inside the functions they run, so `nerfrpn --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# (module, what it provides); a group is listed only if its module is installed.
COMMAND_MODULES = (
    "nerfrpn_jax.data.cli",
    "nerfrpn_jax.nerf.cli",
    "nerfrpn_jax.train.cli",
    "nerfrpn_jax.detect.cli",
    "nerfrpn_jax.pipeline.cli",
    "nerfrpn_jax.demo",
)


def _available_modules():
    for name in COMMAND_MODULES:
        try:
            spec = importlib.util.find_spec(name)
        except ModuleNotFoundError:
            spec = None
        if spec is not None:
            yield importlib.import_module(name)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nerfrpn",
        description="NeRF-RPN in JAX: 3D object proposals directly in radiance fields.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for module in _available_modules():
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
