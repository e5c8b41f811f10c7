"""Rendering whole camera views of a trained field, deterministically, in ray chunks.

``ray_samples`` (the sample positions along a batch of rays, skipping empty space or
stratified) is shared by the train loss (jittered) and rendering (not jittered).
"""

from __future__ import annotations

import functools
import math

import jax
import numpy as np

from nerfrpn_jax.nerf import rays, render


def ray_samples(key, grid, batch, field_config, render_config: render.RenderConfig, randomized: bool):
    """Samples along ``batch``'s rays (origins, directions (R, 3) world) within the grid's box:
    in occupied cells of ``grid`` when ``render_config.skip_empty``, else stratified."""
    o, d = batch["origins"], batch["directions"]
    t_near, t_far = render.ray_box(o, d, grid.bbox_min, grid.bbox_max, render_config.near)
    if render_config.skip_empty:
        return render.occupied_samples(
            key, grid, o, d, t_near, t_far, render_config, randomized, field_config.frame.scale
        )
    return render.stratified_samples(key, t_near, t_far, render_config.n_samples, randomized)


@functools.partial(jax.jit, static_argnames=("field_config", "render_config"))
def render_batch(params, grid, batch, *, field_config, render_config):
    """Deterministic rendering of a batch of rays: rgb (R, 3), depth (R,), opacity (R,)."""
    samples = ray_samples(jax.random.PRNGKey(0), grid, batch, field_config, render_config, randomized=False)
    out = render.render_rays(
        params, field_config, samples, batch["origins"], batch["directions"], batch["background"]
    )
    return {k: out[k] for k in ("rgb", "depth", "opacity")}


def render_image(
    params, grid, cameras: rays.Cameras, index: int, field_config, render_config,
    background=(0.0, 0.0, 0.0), chunk: int = 8192,
):
    """Renders camera ``index``: rgb (H, W, 3) float32 and depth (H, W) metres."""
    o, d = rays.camera_rays(cameras, index)
    h, w = o.shape[:2]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    n = o.shape[0]
    pad = (-n) % chunk
    o = np.concatenate([o, np.zeros((pad, 3), np.float32)])
    d = np.concatenate([d, np.tile(np.float32([[0, 0, 1]]), (pad, 1))])
    bg = np.broadcast_to(np.float32(background), (chunk, 3))
    rgb, depth = [], []
    for s in range(0, n + pad, chunk):
        batch = {"origins": o[s : s + chunk], "directions": d[s : s + chunk], "background": bg}
        out = render_batch(
            params, grid, batch, field_config=field_config, render_config=render_config
        )
        rgb.append(np.asarray(out["rgb"]))
        depth.append(np.asarray(out["depth"]))
    rgb = np.concatenate(rgb)[:n].reshape(h, w, 3)
    depth = np.concatenate(depth)[:n].reshape(h, w)
    return rgb, depth


def psnr(mse: float) -> float:
    """Peak signal-to-noise ratio (dB) of a mean squared error of colours in [0, 1]."""
    return float(-10.0 * math.log10(max(mse, 1e-10)))

