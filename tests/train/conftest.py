"""Shared fixtures of the training tests: a tiny synthetic dataset and tiny configs."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))  # train_toy, train_worker


def make_dataset(out: Path, num_scenes: int = 4, seed: int = 0, max_res: int = 32) -> Path:
    from nerfrpn_jax.data.synth.generate import SynthConfig, generate_dataset

    generate_dataset(out, SynthConfig(num_scenes=num_scenes, seed=seed, max_res=max_res), progress=False)
    return out


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """4 procedural rooms at max-res 32 (split 2 train / 1 val / 1 test)."""
    return make_dataset(tmp_path_factory.mktemp("synth32"))


def tiny_overrides(root: Path, **extra) -> list[str]:
    """``--config.KEY=VALUE`` items that shrink configs/synth_fcos_tiny.py for tests."""
    items = {
        "data.root": str(root),
        "data.max_res": 32,
        "model.backbone_kwargs.width_mult": 0.125,
        "model.backbone_kwargs.depth_mult": 0.25,
        "model.fpn_channels": 8,
        "model.head_convs": 1,
        "model.lowering": "lax",  # fewer ops to compile than the CPU "auto" choice (conv2d)
        "train.batch_size": 2,
        "train.num_steps": 3,
        "train.log_every_steps": 1,
        "train.checkpoint_every_steps": 1,
        "eval.every_epochs": 0,
        "eval.at_end": False,
        "eval.top_ks": (20, 50),
        "postprocess.pre_nms_top_k": 50,
        "postprocess.post_nms_top_k": 50,
        "data.prefetch": 0,
    }
    items.update(extra)
    return [f"--config.{k}={v}" for k, v in items.items()]


def tiny_config(root: Path, config_file: str = "configs/synth_fcos_tiny.py", **extra):
    from nerfrpn_jax.train.cli import resolve_config
    from nerfrpn_jax.train.config_utils import split_overrides

    _, overrides = split_overrides(tiny_overrides(root, **extra))
    return resolve_config(str(REPO / config_file), overrides)


def subprocess_env(cache_dir: Path | None = None, devices: int | None = None) -> dict:
    """Environment for jax subprocesses: CPU, quiet, fast compiles, optional forced device count
    and a shared persistent compilation cache (the same programs compile once across
    subprocesses)."""
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")])
    env["TF_CPP_MIN_LOG_LEVEL"] = "2"
    # LLVM at -O0: compiles several times faster (tiny models, a few steps); same semantics
    flags = ["--xla_backend_optimization_level=0"]
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    if cache_dir is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    return env


@pytest.fixture(scope="session")
def compile_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("jax_cache")
