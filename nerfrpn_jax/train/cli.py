"""`nerfrpn train`: train a proposal network from an ml_collections config.

  nerfrpn train --config configs/NAME.py[:PRESET] --workdir DIR [--resume] [--config.KEY=VALUE ...]

Config overrides use the ml_collections form (``--config.optim.lr=1e-4`` or
``--config.optim.lr 1e-4``) and may appear anywhere after ``train``. Multi-process runs add
``--coordinator-address HOST:PORT --num-processes N --process-id I`` (or the environment
variables of `nerfrpn_jax.distributed`). Exit status (`nerfrpn_jax.cli`): 0 done, 2 bad
config, flags, data or workdir (one line), 3 stopped by the non-finite-loss guard.

jax and the model code are imported inside `run_train`, so ``nerfrpn --help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import sys

from nerfrpn_jax.errors import ConfigError


class _OverrideParser(argparse.ArgumentParser):
    """An ArgumentParser that takes ``--config.KEY=VALUE`` items out before parsing and
    stores them as ``config_overrides`` [(key, raw value), ...] on the namespace."""

    def parse_known_args(self, args=None, namespace=None):
        from nerfrpn_jax.train.config_utils import split_overrides

        args = sys.argv[1:] if args is None else list(args)
        try:
            rest, overrides = split_overrides(args)
        except ConfigError as e:
            self.error(str(e))
        namespace, extras = super().parse_known_args(rest, namespace)
        namespace.config_overrides = getattr(namespace, "config_overrides", []) + overrides
        return namespace, extras


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a NeRF-RPN proposal network",
        description=(
            "Train an RPN (anchor or FCOS head; VGG19, ResNet-50 or Swin-S backbone) from a config file, "
            "data-parallel over all local devices (and processes). Writes config.json, train.log, "
            "tensorboard/ and checkpoints/{latest,best} under --workdir."
        ),
        epilog=(
            "example:\n  nerfrpn train --config configs/synth_fcos_tiny.py --workdir runs/tiny "
            "--config.data.root=data/synth\n"
            "Config overrides: --config.KEY=VALUE, e.g. --config.optim.lr=1e-4 "
            "--config.data.root=data/front3d --config.train.num_steps=100. Presets: "
            "--config configs/fcos_vgg19.py:hypersim (front3d, hypersim, scannet)."
        ),
    )
    # Let --config.KEY=VALUE items through the top-level parse_args (see _OverrideParser).
    parser.__class__ = _OverrideParser
    parser.add_argument("--config", required=True, metavar="FILE[:PRESET]",
                        help="config file with get_config(), e.g. configs/fcos_vgg19.py or "
                             "configs/fcos_vgg19.py:hypersim")
    parser.add_argument("--workdir", help="run directory (required unless --print-config)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the latest checkpoint in --workdir")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved config as JSON and exit")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    from nerfrpn_jax import distributed

    distributed.add_flags(parser)
    parser.set_defaults(func=run_train, config_overrides=[])


def resolve_config(spec: str, overrides):
    """load_config + apply_overrides + the schema check (`presets.check_config`), locked
    against new keys."""
    from nerfrpn_jax.train.config_utils import apply_overrides, load_config
    from nerfrpn_jax.train.presets import check_config

    config = load_config(spec)
    apply_overrides(config, overrides)
    try:
        check_config(config)
    except ValueError as e:
        raise ConfigError(f"{spec}: {e}") from None
    config.lock()
    return config


def run_train(args: argparse.Namespace) -> int:
    config = resolve_config(args.config, args.config_overrides)
    if args.print_config:
        from nerfrpn_jax.train.config_utils import config_to_json

        print(config_to_json(config))
        return 0
    if not args.workdir:
        raise ConfigError("--workdir is required (unless --print-config)")
    from nerfrpn_jax import files

    files.check_output_dir(args.workdir, "--workdir", overwrite=True)

    from nerfrpn_jax import distributed

    try:
        settings = distributed.settings_from_args(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    distributed.initialize(settings)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    logging.getLogger("absl").setLevel(logging.WARNING)

    from nerfrpn_jax.train.loop import train

    result = train(config, args.workdir, resume=args.resume, progress=not args.no_progress)
    print(f"trained to step {result.step}; checkpoints in {result.workdir / 'checkpoints'}")
    return 0
