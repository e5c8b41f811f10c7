"""The train and predict steps: pure functions of (state, batch), pmapped over local devices.

Train step, on each device's share of the global batch (arrays (b, ...), input_pipeline):

1. keys: ``k = fold_in(state.rng, state.step)``; scene i of the global batch is augmented with
   ``fold_in(k_aug, index_i)`` (the same on any number of devices); the model's own key
   (dropout, stochastic depth) is ``fold_in(k_model, index of the device's first scene)``;
2. augmentation (`nerfrpn_jax.data.augment.augment_scene`, each transform with its config
   probability, the padding mask transformed with the grid);
3. loss and gradients (`TrainableModel.loss`), then ``lax.pmean`` over the device axis of the
   gradients, the loss terms and the model state (batch-norm statistics);
4. the non-finite guard: ``finite = isfinite(loss) & all(isfinite(grads))`` -- computed after
   the pmean, so every device takes the same decision -- selects with ``jnp.where`` between
   the updated and the unchanged params / model state / optimizer state. A skipped step still
   advances ``state.step`` (the data order and the schedule follow the iteration);
5. the optimizer update with ``lr = schedule(state.step)`` (`optim.with_learning_rate`);
   with a ``trainable`` mask (`nerfrpn_jax.train.model.trainable_mask`: a frozen RPN under a
   second stage) the gradients and the updates of frozen parameters are zeroed, so neither
   AdamW's moments nor its weight decay move them.

The metrics (replicated) are ``loss``, the loss ``parts``, ``grad_norm`` (global L2 norm before
clipping), ``lr``, ``finite`` (bool) and ``input_finite`` ((b,) bool per scene, False where the
scene's grid holds NaN/inf, to name the culprit in the log).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from nerfrpn_jax.data.augment import augment_scene
from nerfrpn_jax.train import optim
from nerfrpn_jax.train.state import TrainableModel, TrainState
from nerfrpn_jax.training import all_finite, keep_where_finite

AXIS_NAME = "batch"
# Folded into a step key to separate the augmentation and model streams.
_AUG_STREAM, _MODEL_STREAM = 0, 1


def augment_kwargs(augment_config) -> dict | None:
    """`augment_scene` keyword arguments from ``config.augment``; None when it is disabled."""
    if not augment_config.enabled:
        return None
    return dict(
        p_flip=float(augment_config.p_flip),
        p_rot90=float(augment_config.p_rot90),
        p_rotate=float(augment_config.p_rotate),
        max_angle=math.radians(float(augment_config.max_angle_deg)),
        scale_range=(float(augment_config.scale_min), float(augment_config.scale_max)),
    )


def augment_local_batch(key, batch: dict, kwargs: dict | None) -> dict:
    """Augments every scene of a (b, ...) batch with ``fold_in(key, batch["index"][i])``."""
    if kwargs is None:
        return batch

    def one(index, grid, boxes, box_mask, mask):
        out = augment_scene(jax.random.fold_in(key, index), grid, boxes, box_mask, mask=mask, **kwargs)
        return out.grid, out.boxes, out.mask

    grid, boxes, mask = jax.vmap(one)(batch["index"], batch["grid"], batch["boxes"], batch["box_mask"],
                                      batch["mask"])
    return {**batch, "grid": grid, "boxes": boxes, "mask": mask}


def make_train_step(
    model: TrainableModel,
    tx: optax.GradientTransformation,
    schedule: Callable,
    *,
    augment: dict | None,
    axis_name: str | None = AXIS_NAME,
    trainable=None,
) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """The train step (module docstring) for ``jax.pmap(..., axis_name=axis_name)``.

    ``axis_name=None`` gives a single-device step for plain ``jax.jit`` (no collectives).
    ``trainable``: optional pytree of bools like the params (False = frozen).
    """

    def masked(tree):
        if trainable is None:
            return tree
        return jax.tree.map(lambda x, t: x if t else jnp.zeros_like(x), tree, trainable)

    def mean(tree):
        return jax.lax.pmean(tree, axis_name) if axis_name is not None else tree

    def step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        key = jax.random.fold_in(state.rng, state.step)
        batch = augment_local_batch(jax.random.fold_in(key, _AUG_STREAM), batch, augment)
        model_key = jax.random.fold_in(jax.random.fold_in(key, _MODEL_STREAM), batch["index"][0])

        def objective(params):
            return model.loss(params, state.model_state, batch, model_key, axis_name)

        (loss, (parts, model_state)), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        grads, loss, parts, model_state = mean((grads, loss, parts, model_state))
        grads = masked(grads)
        finite = jnp.isfinite(loss) & all_finite(grads)

        lr = schedule(state.step)
        opt_state = optim.with_learning_rate(state.opt_state, lr)
        updates, opt_state = tx.update(grads, opt_state, state.params)
        updates = masked(updates)
        params = optax.apply_updates(state.params, updates)

        def guarded(new, old):
            return keep_where_finite(finite, new, old)

        new_state = state.replace(
            step=state.step + 1,
            params=guarded(params, state.params),
            model_state=guarded(model_state, state.model_state),
            opt_state=guarded(opt_state, state.opt_state),
        )
        metrics = {
            "loss": loss,
            "parts": parts,
            "grad_norm": optax.tree.norm(grads),
            "lr": lr,
            "finite": finite,
            "input_finite": jnp.all(jnp.isfinite(batch["grid"]), axis=tuple(range(1, batch["grid"].ndim))),
        }
        return new_state, metrics

    return step


def pmap_train_step(step: Callable, *, devices=None, axis_name: str = AXIS_NAME):
    """``jax.pmap`` of a train step; the state argument is donated.

    ``devices=None`` maps over the local devices of every process with collectives across all
    of them; an explicit list confines the step (and its collectives) to those devices.
    """
    return jax.pmap(step, axis_name=axis_name, devices=devices, donate_argnums=(0,))


def make_predict_step(model: TrainableModel) -> Callable[[TrainState, dict], dict]:
    """``(state, batch) -> proposals`` (`TrainableModel.predict`), for pmap; no collectives."""

    def predict(state: TrainState, batch: dict) -> dict:
        return model.predict(state.params, state.model_state, batch)

    return predict
