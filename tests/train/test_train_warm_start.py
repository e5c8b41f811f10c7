"""`config.train.init_from`: a fresh run starts from another detector checkpoint's variables."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from nerfrpn_jax.testing import random_model
from nerfrpn_jax.train.loop import TrainSetupError, warm_start
from nerfrpn_jax.train.trained_model import load_model
from nerfrpn_jax.train.state import TrainState


def _random_state(config, tx) -> TrainState:
    variables = dict(random_model(config, seed=3).variables)
    params = variables.pop("params")
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state=variables,
                      opt_state=tx.init(params), rng=jax.random.PRNGKey(0))


def test_warm_start_takes_the_shipped_variables_and_a_fresh_optimizer():
    shipped = load_model()
    tx = optax.adam(1e-3)
    state = _random_state(shipped.config, tx)
    warm, note = warm_start(state, "shipped", tx)
    assert note.startswith("warm start from ") and f"checkpoint, step {shipped.step})" in note
    assert shipped.path in note
    want = shipped.variables
    for got, ref in zip(jax.tree.leaves(warm.params), jax.tree.leaves(want["params"])):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    stats = {k: v for k, v in want.items() if k != "params"}
    assert jax.tree.structure(warm.model_state) == jax.tree.structure(stats)
    for got, ref in zip(jax.tree.leaves(warm.model_state), jax.tree.leaves(stats)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    moments = [np.asarray(x) for x in jax.tree.leaves(warm.opt_state) if np.ndim(x) > 0]
    assert moments and all(not m.any() for m in moments)  # Adam moments start at zero
    assert int(warm.step) == 0


def test_warm_start_names_the_first_mismatching_variable():
    shipped = load_model()
    other = shipped.config.copy_and_resolve_references()
    other.model.fpn_channels = 16
    tx = optax.adam(1e-3)
    with pytest.raises(TrainSetupError, match=r"init_from=shipped: params.*shape"):
        warm_start(_random_state(other, tx), "shipped", tx)
