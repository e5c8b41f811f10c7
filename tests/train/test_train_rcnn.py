"""Stage 2 in the trainer: labels in the batches, one jit-compiled step with the RPN frozen
(its parameters bit-identical, the second stage's moved), the warm start of a two-stage model
from an RPN checkpoint, and the config check."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import tiny_config

from nerfrpn_jax.data.layout import load_scene
from nerfrpn_jax.data.synth import CATEGORIES
from nerfrpn_jax.testing import random_model
from nerfrpn_jax.train import input_pipeline as ip
from nerfrpn_jax.train import loop as loop_lib
from nerfrpn_jax.train import optim, presets
from nerfrpn_jax.train import step as step_lib
from nerfrpn_jax.train.model import build_trainable, category_names, trainable_mask
from nerfrpn_jax.train.state import TrainState

RCNN_TINY = {"rcnn.num_rois": 16, "rcnn.num_samples": 16, "rcnn.conv_width": 8, "rcnn.head_convs": 1,
             "train.init_from": ""}


@pytest.fixture(scope="module")
def setup(synth_root):
    config = tiny_config(synth_root, "configs/synth_rcnn_tiny.py", **RCNN_TINY)
    names = ip.load_split_names(synth_root, "", "train")
    info = ip.scan_split(synth_root, names, pad_multiple=32)
    source = ip.SceneSource(synth_root, categories=category_names(config))
    batch = ip.make_host_batch(source, info, [0, 1], [0, 1], local_devices=1)
    loaded = random_model(config, seed=1)
    variables = dict(loaded.variables)
    params = variables.pop("params")
    return config, names, batch, params, variables


def test_batches_carry_the_category_ids_of_the_labels_files(synth_root, setup):
    _, names, batch, *_ = setup
    labels, mask = batch.arrays["labels"][0], batch.arrays["box_mask"][0]
    for i, name in enumerate(names[:2]):
        scene = load_scene(synth_root, name)
        want = [CATEGORIES.index(c) + 1 for c in scene.categories]
        np.testing.assert_array_equal(labels[i][mask[i]], want)
        assert (labels[i][~mask[i]] == -1).all()


def test_unknown_category_is_a_dataset_error_naming_the_file(synth_root, setup):
    _, names, *_ = setup
    source = ip.SceneSource(synth_root, categories=("bed",))
    with pytest.raises(ip.DatasetError, match=r"labels/.*not in the config's vocabulary"):
        [source.labels(n) for n in names]


def test_frozen_rpn_step_trains_only_the_second_stage(setup):
    config, _, batch, params, model_state = setup
    model = build_trainable(config)
    tx = optim.make_optimizer(config.optim)
    mask = trainable_mask(config, params)
    assert set(mask) == {"features", "head", "rcnn"}
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state=model_state,
                       opt_state=tx.init(params), rng=jax.random.PRNGKey(0))
    step = jax.jit(step_lib.make_train_step(model, tx, optim.make_schedule(config.optim, 10),
                                            augment=step_lib.augment_kwargs(config.augment),
                                            axis_name=None, trainable=mask))
    arrays = jax.tree.map(lambda x: x[0], batch.arrays)
    new, metrics = step(state, arrays)
    assert bool(metrics["finite"])
    assert {"rcnn_objectness", "rcnn_box", "rcnn_category", "rcnn_foreground"} <= set(metrics["parts"])
    assert float(metrics["parts"]["rcnn_foreground"]) >= 1  # appended GT boxes are foreground
    for key in ("features", "head"):
        for a, b in zip(jax.tree.leaves(new.params[key]), jax.tree.leaves(params[key])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    moved = [not np.array_equal(np.asarray(a), np.asarray(b))
             for a, b in zip(jax.tree.leaves(new.params["rcnn"]), jax.tree.leaves(params["rcnn"]))]
    assert all(moved)
    for a, b in zip(jax.tree.leaves(new.model_state), jax.tree.leaves(model_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # frozen batch norm
    out = jax.eval_shape(model.predict, params, model_state, arrays)
    k = config.rcnn.num_rois
    assert out["boxes"].shape == (2, k, 7) and out["categories"].shape == (2, k)


def test_warm_start_from_an_rpn_keeps_the_second_stage_initialisation(setup, monkeypatch):
    _, _, _, params, model_state = setup
    rpn = type("Loaded", (), {})()  # an RPN checkpoint: the same variables without "rcnn"
    rpn.variables = {"params": {k: v for k, v in params.items() if k != "rcnn"}, **model_state}
    rpn.path, rpn.kind, rpn.step = "rpn_ckpt", "best", 7
    monkeypatch.setattr("nerfrpn_jax.train.trained_model.load_model", lambda source: rpn)
    tx = optax.adam(1e-3)
    fresh = jax.tree.map(lambda x: x + 1.0, params)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=fresh, model_state=model_state,
                       opt_state=tx.init(fresh), rng=jax.random.PRNGKey(0))
    warm, note = loop_lib.warm_start(state, "some/run", tx)
    assert "rpn_ckpt" in note
    for key, want in (("features", params), ("head", params), ("rcnn", fresh)):
        for a, b in zip(jax.tree.leaves(warm.params[key]), jax.tree.leaves(want[key])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # an RPN checkpoint that lacks a non-rcnn variable is still refused
    rpn.variables = {"params": {"head": params["head"]}, **model_state}
    with pytest.raises(ValueError, match=r"params\['features'\].*missing"):
        loop_lib.warm_start(state, "some/run", tx)


def test_an_rpn_warm_starts_from_a_two_stage_checkpoint(setup, monkeypatch):
    """The reverse direction (an RPN config with ``init_from="shipped"`` when the shipped model
    is two-stage): the RPN's variables are taken, the second stage's left."""
    _, _, _, params, model_state = setup
    two_stage = type("Loaded", (), {})()
    two_stage.variables = {"params": params, **model_state}
    two_stage.path, two_stage.kind, two_stage.step = "two_stage_ckpt", "latest", 9
    monkeypatch.setattr("nerfrpn_jax.train.trained_model.load_model", lambda source: two_stage)
    tx = optax.adam(1e-3)
    rpn_params = {k: jax.tree.map(lambda x: x + 1.0, v) for k, v in params.items() if k != "rcnn"}
    state = TrainState(step=jnp.zeros((), jnp.int32), params=rpn_params, model_state=model_state,
                       opt_state=tx.init(rpn_params), rng=jax.random.PRNGKey(0))
    warm, note = loop_lib.warm_start(state, "shipped", tx)
    assert "two_stage_ckpt" in note and "its RPN only" in note
    assert set(warm.params) == {"features", "head"}
    for key in ("features", "head"):
        for a, b in zip(jax.tree.leaves(warm.params[key]), jax.tree.leaves(params[key])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_check_config_names_missing_rcnn_keys(setup):
    config = setup[0].copy_and_resolve_references()
    presets.check_config(config)
    with config.unlocked():
        del config.rcnn["num_rois"]
    with pytest.raises(ValueError, match=r"rcnn\.num_rois"):
        presets.check_config(config)


def test_grid_branch_warm_starts_beside_a_head_without_it_and_trains(synth_root, setup, monkeypatch):
    """A second stage with the input-grid branch and jittered GT RoIs, warm-started from a
    two-stage checkpoint without the branch: the checkpoint's arrays are taken, the branch keeps
    its initialisation, and one frozen-RPN step moves the branch."""
    batch = setup[2]
    without = tiny_config(synth_root, "configs/synth_rcnn_tiny.py", **RCNN_TINY,
                          **{"rcnn.grid_width": 0, "rcnn.jitter_gt": 0})
    old_variables = dict(random_model(without, seed=1).variables)
    old_params = old_variables.pop("params")
    model_state = old_variables
    config = tiny_config(synth_root, "configs/synth_rcnn_tiny.py", **RCNN_TINY,
                         **{"rcnn.grid_width": 2, "rcnn.grid_pool_size": 4, "rcnn.jitter_gt": 1})
    params = dict(random_model(config, seed=2).variables)["params"]
    branch = {"grid_conv_0", "grid_conv_1", "grid_embed", "grid_objectness", "grid_deltas", "grid_category"}
    assert set(params["rcnn"]) == set(old_params["rcnn"]) | branch
    old = type("Loaded", (), {})()
    old.variables = {"params": old_params, **model_state}
    old.path, old.kind, old.step = "two_stage_ckpt", "latest", 5
    monkeypatch.setattr("nerfrpn_jax.train.trained_model.load_model", lambda source: old)
    tx = optim.make_optimizer(config.optim)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state=model_state,
                       opt_state=tx.init(params), rng=jax.random.PRNGKey(0))
    warm, _ = loop_lib.warm_start(state, "some/run", tx)
    for name in set(params["rcnn"]):
        want = params["rcnn"][name] if name in branch else old_params["rcnn"][name]
        for a, b in zip(jax.tree.leaves(warm.params["rcnn"][name]), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    model = build_trainable(config)
    step = jax.jit(step_lib.make_train_step(model, tx, optim.make_schedule(config.optim, 10),
                                            augment=step_lib.augment_kwargs(config.augment),
                                            axis_name=None, trainable=trainable_mask(config, warm.params)))
    new, metrics = step(warm, jax.tree.map(lambda x: x[0], batch.arrays))
    assert bool(metrics["finite"])
    assert not np.array_equal(np.asarray(new.params["rcnn"]["grid_deltas"]["kernel"]),
                              np.asarray(warm.params["rcnn"]["grid_deltas"]["kernel"]))
