"""The NeRF train state and step: ``(state, grid, batch, key) -> (state, stats)``.

`apply_step` is a pure function of its array arguments (the configs are static), with no
host-side state, so it can be jitted as is (`train_step`, the state donated) or vmapped over
a leading scene axis of (state, grid, batch, key) to fit many scenes at once. Ray batches are
drawn on the host (`nerfrpn_jax.nerf.ray_pool`), so the compiled step does not depend on the
number of images.

A step whose loss or gradients are not finite changes nothing but the step counter
(`nerfrpn_jax.training.keep_where_finite`); the loop counts them (`NonFiniteGuard`).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from nerfrpn_jax import training
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import occupancy
from nerfrpn_jax.nerf.fit_config import TrainConfig
from nerfrpn_jax.nerf.losses import ray_batch_loss


class TrainState(NamedTuple):
    """step () int32 iterations done; params the field's; opt_state `make_optimizer`'s."""

    step: jax.Array
    params: field_lib.Params
    opt_state: Any


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam (``adam_b1/b2/eps``) with the learning rate decayed exponentially from ``lr`` to
    ``lr_final`` over ``steps``, and L2 weight decay on the MLPs (not the hash table)."""
    schedule = optax.exponential_decay(
        config.lr, max(config.steps, 1), config.lr_final / config.lr
    )
    decay_mask = {"hash": False, "density": True, "colour": True}
    return optax.chain(
        optax.add_decayed_weights(
            config.mlp_weight_decay,
            mask=lambda p: {k: jax.tree_util.tree_map(lambda _: decay_mask[k], v) for k, v in p.items()},
        ),
        optax.scale_by_adam(config.adam_b1, config.adam_b2, config.adam_eps),
        optax.scale_by_learning_rate(schedule),
    )


@functools.partial(jax.jit, static_argnums=(1, 2))
def init_state(key, field_config: field_lib.FieldConfig, config: TrainConfig) -> TrainState:
    """Fresh parameters and optimizer state (one compiled call, not hundreds of small ones)."""
    params = field_lib.init_field(key, field_config)
    return TrainState(jnp.zeros((), jnp.int32), params, make_optimizer(config).init(params))


def apply_step(state: TrainState, grid, batch, key, *, field_config, render_config, config):
    """One Adam step on a batch of rays.

    Args:
      state: the train state (donated by `train_step`).
      grid: the occupancy grid.
      batch: origins, directions (R, 3) world; rgb (R, 3) target; background (R, 3);
        optionally depth (R,) metres along the unit ray (0 = unknown).
      key: PRNG key for the sample jitter.

    Returns:
      (new state, stats dict of scalars: loss, mse, samples (evaluated, valid), ...,
      finite). A step whose loss or gradients are not finite changes nothing but the step
      counter (``finite`` False); `nerfrpn_jax.nerf.fit.fit` stops after
      ``max_consecutive_nonfinite`` of them.
    """
    grads, stats = jax.grad(ray_batch_loss, has_aux=True)(
        state.params, grid, batch, key, field_config, render_config, config
    )
    updates, opt_state = make_optimizer(config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    finite = jnp.isfinite(stats["loss"]) & training.all_finite(grads)
    stats["finite"] = finite
    return TrainState(
        state.step + 1,
        training.keep_where_finite(finite, params, state.params),
        training.keep_where_finite(finite, opt_state, state.opt_state),
    ), stats


# The jitted step; ``state`` is donated.
train_step = jax.jit(
    apply_step, static_argnames=("field_config", "render_config", "config"), donate_argnums=(0,)
)


# The jitted occupancy-grid update (`nerfrpn_jax.nerf.occupancy.update`); ``grid`` is donated.
update_occupancy = jax.jit(
    occupancy.update, static_argnames=("field_config", "config"), donate_argnums=(1,)
)
