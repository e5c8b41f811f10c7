"""The train state, the model interface the trainer needs, and replication helpers.

`TrainState` is everything a resumed run needs on the device side: the iteration counter,
the parameters, the model's other variable collections (batch-norm statistics), the
optimizer state and the base PRNG key. Host-side counters (consecutive non-finite steps,
the best metric) travel in the checkpoint's metadata (`nerfrpn_jax.train.checkpoint`).

`TrainableModel` is the small interface between a detector and the trainer (built from a
config by `nerfrpn_jax.train.model.build_trainable`):

* ``init(key, batch) -> (params, model_state)``: variables for a batch of ``(b, ...)``
  arrays (input_pipeline's per-device layout without the device axis);
* ``loss(params, model_state, batch, key, axis_name) -> (loss, (parts, new_model_state))``:
  the training objective on a device's share of the batch, with ``parts`` a dict of scalar
  loss terms. ``axis_name`` is the pmap axis (None on one device); the loss may use it for
  cross-device batch norm or to normalise by counts over the whole global batch. Contract:
  the MEAN over devices of the returned losses is the objective of the global batch (the
  trainer averages gradients with ``lax.pmean``);
* ``predict(params, model_state, batch) -> dict`` with ``boxes`` (b, K, 7) voxels,
  ``scores`` (b, K) and ``valid`` (b, K) bool: proposals after post-processing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import jax_utils


@flax.struct.dataclass
class TrainState:
    """Device-side training state (a pytree).

    Attributes:
      step: int32 scalar, iterations done (skipped non-finite steps included).
      params: the model parameters.
      model_state: the model's other variable collections, e.g. {"batch_stats": ...}.
      opt_state: the optimizer state (`nerfrpn_jax.train.optim.make_optimizer`).
      rng: uint32 (2,) base PRNG key; step k uses ``fold_in(rng, k)``.
    """

    step: jax.Array
    params: Any
    model_state: Any
    opt_state: Any
    rng: jax.Array


@dataclasses.dataclass(frozen=True)
class TrainableModel:
    """What the trainer needs from a detector (module docstring)."""

    init: Callable
    loss: Callable
    predict: Callable
    description: str = ""


def create_train_state(
    model: TrainableModel, tx: optax.GradientTransformation, example_batch: dict, seed: int
) -> TrainState:
    """Initialises parameters (jit-compiled, so the forward pass is not run) and the optimizer.

    ``example_batch`` holds (b, ...) arrays (any b >= 1); the keys derive from ``seed``:
    parameters from ``fold_in(key(seed), 0)``, the training stream from ``fold_in(key(seed), 1)``.
    """
    base = jax.random.PRNGKey(int(seed))
    params, model_state = jax.jit(model.init)(jax.random.fold_in(base, 0), example_batch)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        model_state=model_state,
        opt_state=tx.init(params),
        rng=jax.random.fold_in(base, 1),
    )


def replicate(tree, devices=None, axis_name: str = "batch"):
    """Copies a pytree onto every given (default: local) device, leading device axis, for pmap.

    The arrays are sharded over a mesh axis named like the pmap axis (``axis_name``): that is
    the sharding the pmapped step returns, so the step compiles once, not once more on its
    second call.
    """
    return jax_utils.replicate(tree, devices, axis_name=axis_name)


def unreplicate_to_host(tree):
    """The first local device's copy of a replicated pytree (leading device axis), as host
    numpy arrays. Each device holds a (1, ...) slice; only that one slice is copied."""

    def first(x):  # [0, ...] keeps scalars as 0-d arrays (not numpy scalars)
        if hasattr(x, "addressable_shards"):
            return np.asarray(x.addressable_shards[0].data)[0, ...]
        return np.asarray(x)[0, ...]

    return jax.tree.map(first, tree)

