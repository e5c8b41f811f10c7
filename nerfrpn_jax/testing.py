"""Random stand-ins for trained models, for tests and timings (never for results).

`random_model(config)` is a `nerfrpn_jax.train.trained_model.LoadedModel` of a training
config with `random_variables`: the detector's structure with host-drawn values;
`shrink_two_stage(config)` makes a two-stage config small enough for such tests.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.train.trained_model import (
    LoadedModel,
    abstract_variables,
    build_from_config,
    trained_max_res,
)


def random_variables(detector, seed: int = 0) -> dict:
    """Random variables of the detector's structure, drawn on the host: He-normal kernels
    (std sqrt(2 / fan_in)), zero biases, unit norm scales and per-level scales, batch-norm
    mean 0 / var 1. Not the modules' own initialisers (whose compiled init takes ~40 s on
    a 2-core CPU even for the tiny model): for timing and tests only."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        shape, dtype = leaf.shape, leaf.dtype
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1])) or 1
            return jnp.asarray(rng.normal(0.0, math.sqrt(2.0 / fan_in), shape), dtype)
        if name in ("bias", "mean"):
            return jnp.zeros(shape, dtype)
        return jnp.ones(shape, dtype)  # norm scales, batch-norm var, FCOS level scales

    return jax.tree_util.tree_map_with_path(draw, abstract_variables(detector))


def random_model(config, seed: int = 0) -> LoadedModel:
    """A detector of a training config with `random_variables` (for timing and tests)."""
    detector = build_from_config(config)
    return LoadedModel(detector, dict(random_variables(detector, seed)), config, trained_max_res(config), "",
                       "random", 0)


def shrink_two_stage(config):
    """A two-stage training config (e.g. configs/synth_rcnn_tiny.py) shrunk in place to test size
    and returned: 8-channel FPN, 1-conv heads of width 8, 32 -> 16 proposals, 16 RoIs, no score
    threshold and NMS 0.9 at test time (random objectness: keep every box), 32-voxel grids."""
    c = config
    c.model.fpn_channels = 8
    c.model.head_convs = 1
    c.model.lowering = "lax"
    c.postprocess.pre_nms_top_k = 32
    c.postprocess.post_nms_top_k = 16
    c.rcnn.num_rois = 16
    c.rcnn.conv_width = 8
    c.rcnn.head_convs = 1
    c.rcnn.score_threshold = 0.0
    c.rcnn.nms_iou = 0.9
    c.data.max_res = 32
    return c
