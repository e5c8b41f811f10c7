"""The train step on one device: updates, the non-finite guard, per-scene augmentation keys."""

from __future__ import annotations

import functools

import jax
import ml_collections
import numpy as np
import pytest

from nerfrpn_jax.train import input_pipeline as ip
from nerfrpn_jax.train import optim
from nerfrpn_jax.train import step as step_lib
from nerfrpn_jax.train.state import create_train_state
from train_toy import toy_trainable

AUGMENT = ml_collections.ConfigDict(dict(enabled=True, p_flip=0.5, p_rot90=0.5, p_rotate=0.5,
                                         max_angle_deg=10.0, scale_min=0.9, scale_max=1.1))
OPTIM = ml_collections.ConfigDict(dict(lr=0.05, weight_decay=1e-3, b1=0.9, b2=0.999, eps=1e-8,
                                       schedule="constant", warmup_fraction=0.3, div_factor=25.0,
                                       final_div_factor=1e4, grad_clip_norm=0.1))


@pytest.fixture(scope="module")
def setup(synth_root):
    names = ip.load_split_names(synth_root, "", "train")
    info = ip.scan_split(synth_root, names, square_xy=True)
    batch = ip.make_host_batch(ip.SceneSource(synth_root), info, [0, 1], [0, 1], local_devices=1)
    arrays = jax.tree.map(lambda x: x[0], batch.arrays)  # (b, ...) for the single-device step
    model = toy_trainable()
    tx = optim.make_optimizer(OPTIM)
    state = create_train_state(model, tx, arrays, seed=0)
    step = jax.jit(step_lib.make_train_step(model, tx, optim.make_schedule(OPTIM, 10),
                                            augment=step_lib.augment_kwargs(AUGMENT), axis_name=None))
    return state, step, arrays


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_finite_step_updates_everything(setup):
    state, step, arrays = setup
    new, metrics = step(state, arrays)
    assert bool(metrics["finite"]) and np.isfinite(float(metrics["loss"])) and int(new.step) == 1
    assert np.asarray(metrics["input_finite"]).tolist() == [True, True]
    assert float(metrics["lr"]) == pytest.approx(0.05)
    assert not _leaves_equal(new.params, state.params)
    assert not _leaves_equal(new.model_state, state.model_state)  # batch-norm running statistics
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(new.params))
    again, _ = step(new, arrays)  # the loss goes down on a repeated batch at this lr
    later, m2 = step(again, arrays)
    assert float(m2["loss"]) < float(metrics["loss"])


def test_nonfinite_loss_leaves_the_state_unchanged(setup):
    state, step, arrays = setup
    poisoned = dict(arrays)
    grid = np.array(arrays["grid"])
    grid[1, 3, 4, 5, 3] = np.nan  # one NaN voxel in scene 1
    poisoned["grid"] = grid
    new, metrics = step(state, poisoned)
    assert not bool(metrics["finite"])
    # NaN reaches the loss or, through the batch-norm backward pass, at least the gradients
    assert not (np.isfinite(float(metrics["loss"])) and np.isfinite(float(metrics["grad_norm"])))
    assert np.asarray(metrics["input_finite"]).tolist() == [True, False]
    assert int(new.step) == int(state.step) + 1  # the data order moves on
    assert _leaves_equal(new.params, state.params)
    assert _leaves_equal(new.opt_state, state.opt_state)
    assert _leaves_equal(new.model_state, state.model_state)


def test_a_scene_is_augmented_by_its_global_index_not_its_slot(setup):
    _, _, arrays = setup
    kwargs = step_lib.augment_kwargs(AUGMENT)
    augment = jax.jit(functools.partial(step_lib.augment_local_batch, kwargs=kwargs))
    key = jax.random.PRNGKey(3)

    def arrange(slots, indices):  # scenes of `arrays` in the given slots, with the given global indices
        out = jax.tree.map(lambda x: x[np.asarray(slots)], arrays)
        return dict(out, index=np.asarray(indices, np.int32))

    base = augment(key, arrange([0, 1], [0, 1]))
    swapped = augment(key, arrange([1, 0], [1, 0]))  # same scenes and indices, other slots
    relabelled = augment(key, arrange([1, 0], [0, 1]))  # scene 1 now has global index 0
    for k in ("grid", "boxes", "mask"):
        np.testing.assert_array_equal(np.asarray(base[k][1]), np.asarray(swapped[k][0]))
    assert any(not np.array_equal(np.asarray(relabelled[k][0]), np.asarray(base[k][1]))
               for k in ("grid", "boxes"))
    assert step_lib.augment_kwargs(ml_collections.ConfigDict(dict(AUGMENT, enabled=False))) is None
