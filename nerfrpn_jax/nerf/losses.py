"""The NeRF train loss: pure functions of the field parameters and a batch of rays.

Photometric MSE; with depth maps, the L1 error of the rendered depth, a window term that
concentrates each ray's weights near the known surface, the misses' opacity, and optionally
a solidity prior behind surfaces (weights and widths: `nerfrpn_jax.nerf.fit_config.TrainConfig`).
Rays cut by the render config's sample budget are left out of every term.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import render
from nerfrpn_jax.nerf.fit_config import TrainConfig
from nerfrpn_jax.nerf.views import ray_samples


def depth_window_loss(weights, samples: render.Samples, depth, window: float):
    """(R,) one minus the compositing weight within ``window`` metres of ``depth`` (R,).

    Sample i stands for the interval ``t_i -+ dt_i / 2``; it counts with the fraction of
    that interval inside ``[depth - window, depth + window]``, so the loss has a gradient
    even when no sample centre falls in the window.
    """
    lo = jnp.maximum(samples.t - samples.dt / 2, depth[:, None] - window)
    hi = jnp.minimum(samples.t + samples.dt / 2, depth[:, None] + window)
    share = jnp.clip(hi - lo, 0.0, None) / jnp.maximum(samples.dt, 1e-9)
    return 1.0 - jnp.sum(weights * share, axis=-1)


def solid_loss(params, field_config, batch, key, config: TrainConfig):
    """(R,) hinge on the log density at a random point up to ``solid_depth`` metres behind
    each ray's known surface (just past the depth window): objects are solid."""
    u = jax.random.uniform(jax.random.fold_in(key, 7), batch["depth"].shape)
    t = batch["depth"] + config.depth_window + u * config.solid_depth
    points = batch["origins"] + t[:, None] * batch["directions"]
    _, g = field_lib.geometry(params, field_config, points)
    return jax.nn.relu(config.solid_log_density - g[..., 0])


def masked_mean(values, mask):
    """Mean of ``values`` where ``mask`` holds (0 where it never does); both (R,)."""
    return jnp.sum(jnp.where(mask, values, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def ray_batch_loss(params, grid, batch, key, field_config, render_config, config: TrainConfig):
    """The train loss of a batch of rays (module docstring) and its stats.

    Args: as `nerfrpn_jax.nerf.step.train_step` (``key`` jitters the samples and places the
    solidity points).

    Returns:
      (loss scalar, stats dict of scalars: mse, samples (valid), evaluated, complete (the
      fraction of rays within the sample budget), depth_l1, depth_window, solid, empty (the
      depth terms, with depth), loss).
    """
    samples = ray_samples(key, grid, batch, field_config, render_config, randomized=True)
    out = render.render_rays(
        params, field_config, samples, batch["origins"], batch["directions"], batch["background"],
        render_config.sample_budget,
    )
    complete = out["complete"]  # rays cut by the sample budget are left out of the loss
    mse = masked_mean(jnp.mean((out["rgb"] - batch["rgb"]) ** 2, axis=-1), complete)
    loss = mse
    stats = {
        "mse": mse,
        "samples": jnp.sum(samples.valid),
        "evaluated": out["evaluated"],
        "complete": jnp.mean(complete),
    }
    if "depth" in batch:
        hit = (batch["depth"] > 0) & complete
        l1 = jnp.abs(out["depth"] - batch["depth"]) * field_config.frame.scale
        depth_l1 = masked_mean(l1, hit)
        window = depth_window_loss(out["weights"], samples, batch["depth"], config.depth_window)
        depth_window = masked_mean(window, hit)
        loss = loss + config.depth_weight * depth_l1 + config.depth_window_weight * depth_window
        stats["depth_l1"] = depth_l1
        stats["depth_window"] = depth_window
        if config.solid_weight > 0:
            solid = solid_loss(params, field_config, batch, key, config)
            loss = loss + config.solid_weight * masked_mean(solid, hit)
            stats["solid"] = masked_mean(solid, hit)
        if config.empty_weight > 0:
            empty = masked_mean(out["opacity"], (batch["depth"] <= 0) & complete)
            loss = loss + config.empty_weight * empty
            stats["empty"] = empty
    stats["loss"] = loss
    return loss, stats
