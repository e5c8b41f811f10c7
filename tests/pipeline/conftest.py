"""Tiny fields and a tiny random detector for the one-graph tests.

The field is a 2-level hash grid with 8-wide MLPs whose table entries are spread to
[-1, 1] (instead of instant-ngp's 1e-4) so the density varies over the grid; the detector
is the CPU config shrunk further (16 FPN channels, one head conv, 32^3 training cube) with
random variables (`nerfrpn_jax.testing.random_model`); a two-stage variant adds a tiny
second stage (configs/synth_rcnn_tiny.py shrunk the same way, two categories).
"""

import jax
import numpy as np
import pytest

from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid, sampler

TRAINED_MAX_RES = 32
BBOX_MIN = (0.0, 0.0, 0.0)
BBOX_MAX = (2.0, 1.5, 1.0)


def tiny_detector_config(max_res: int = TRAINED_MAX_RES):
    from pathlib import Path

    from nerfrpn_jax.train.cli import resolve_config

    c = resolve_config(str(Path(__file__).resolve().parents[2] / "configs" / "synth_fcos_tiny.py"), [])
    c.unlock()
    c.model.fpn_channels = 16
    c.model.head_convs = 1
    c.model.lowering = "lax"  # compiles fastest at this size
    c.postprocess.pre_nms_top_k = 64
    c.postprocess.post_nms_top_k = 16
    c.postprocess.nms_iou = 0.3
    c.data.max_res = max_res
    return c


def tiny_two_stage_config(max_res: int = TRAINED_MAX_RES):
    from pathlib import Path

    from nerfrpn_jax.train.cli import resolve_config

    c = resolve_config(str(Path(__file__).resolve().parents[2] / "configs" / "synth_rcnn_tiny.py"), [])
    c.unlock()
    base = tiny_detector_config(max_res)
    c.model, c.postprocess, c.data.max_res = base.model, base.postprocess, max_res
    c.rcnn.num_rois = 16
    c.rcnn.conv_width = 8
    c.rcnn.head_convs = 1
    c.rcnn.categories = ("bed", "chair")
    c.rcnn.score_threshold = 0.0  # random objectness: keep every box
    c.rcnn.nms_iou = 0.9
    # Two passes of the head (the shipped model runs 4): the one graph holds the loop too. With
    # random weights every pass rescales the boxes at random, so more passes would compare
    # boxes hundreds of voxels wide.
    c.rcnn.refine_steps = 2
    return c


def tiny_field(seed: int = 0):
    """(params, config) of a small random field over `BBOX_MIN` .. `BBOX_MAX` (metres)."""
    grid = hashgrid.HashGridConfig(n_levels=2, n_features=2, log2_table_size=10, base_resolution=4,
                                   per_level_scale=2.0)
    config = field_lib.FieldConfig(grid=grid, frame=field_lib.FieldFrame.enclosing(BBOX_MIN, BBOX_MAX, 0.05),
                                   width=8)
    params = field_lib.init_field(jax.random.PRNGKey(seed), config)
    params["hash"] = params["hash"] * (1.0 / hashgrid.TABLE_INIT_RANGE)
    return params, config


@pytest.fixture(scope="session")
def field():
    return tiny_field()


@pytest.fixture(scope="session")
def model():
    from nerfrpn_jax.testing import random_model

    return random_model(tiny_detector_config(), seed=3)


@pytest.fixture(scope="session")
def sampling_grid():
    """A (40, 30, 20) grid over the scene box: resampled by 0.8 to the 32-voxel cube."""
    return GridFrame(BBOX_MIN, BBOX_MAX, (40, 30, 20))


@pytest.fixture(scope="session")
def directions():
    return sampler.sphere_directions(4)


def as_float64(tree):
    return jax.tree.map(lambda a: np.asarray(a, np.float64), tree)


@pytest.fixture(scope="session")
def two_stage_model():
    from nerfrpn_jax.testing import random_model

    return random_model(tiny_two_stage_config(), seed=4)
