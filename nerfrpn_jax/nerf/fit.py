"""Fitting a field to posed images: the loop (`fit`) and the held-out evaluation.

`fit` reads a scene folder, writes the run folder's config and cameras
(`nerfrpn_jax.nerf.run_folder`), runs `nerfrpn_jax.nerf.step.train_step` on host-drawn ray
batches (`nerfrpn_jax.nerf.ray_pool`) with occupancy-grid updates every
``occupancy_every`` steps, checkpoints, and evaluates the held-out views (`evaluate_views`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Optional

import jax
import numpy as np

from nerfrpn_jax import training
from nerfrpn_jax.nerf import hashgrid, occupancy, rays, render, run_folder
from nerfrpn_jax.nerf.fit_config import (
    DEFAULT_OCCUPANCY,
    DEFAULT_RENDER,
    EVAL_SAMPLES_PER_RAY,
    TrainConfig,
    default_field_config,
    default_grid,
)
from nerfrpn_jax.nerf.ray_pool import RayPool, scene_background
from nerfrpn_jax.nerf.step import init_state, train_step, update_occupancy
from nerfrpn_jax.nerf.views import psnr, render_image
from nerfrpn_jax.training import NonFiniteLossError


def _target_image(posed: rays.PosedImages, i: int, background) -> np.ndarray:
    rgb = posed.rgb[i]
    if posed.alpha is not None:
        a = posed.alpha[i][..., None]
        rgb = rgb * a + np.float32(background) * (1.0 - a)
    return rgb


def evaluate_views(params, grid, posed: rays.PosedImages, field_config, render_config, background):
    """PSNR (dB) of each view of ``posed`` rendered deterministically, and the renders."""
    values, images = [], []
    for i in range(len(posed.cameras)):
        rgb, _ = render_image(params, grid, posed.cameras, i, field_config, render_config, background)
        target = _target_image(posed, i, background)
        values.append(psnr(float(np.mean((np.clip(rgb, 0, 1) - target) ** 2))))
        images.append(rgb)
    return values, images


def fit(
    scene_dir: str,
    run_dir: str,
    config: TrainConfig = TrainConfig(),
    grid_config: Optional[hashgrid.HashGridConfig] = None,
    render_config: render.RenderConfig = DEFAULT_RENDER,
    occupancy_config: occupancy.OccupancyConfig = DEFAULT_OCCUPANCY,
    eval_render_config: Optional[render.RenderConfig] = None,
    progress: bool = True,
    scene: Optional[rays.Capture] = None,
) -> dict:
    """Fits a field to a scene folder and writes a run folder.

    ``grid_config`` None takes `default_grid` of the training images' larger side;
    ``eval_render_config`` None renders (held-out views, and later `render` / `run_folder.load_run`) like
    ``render_config`` with at least `EVAL_SAMPLES_PER_RAY` samples per ray and no budget.

    Returns:
      the metrics dict also written to RUN_DIR/metrics.json: psnr_test (mean over held-out
      views, dB), psnr_test_views, eval_split ("test", or "train" when nothing is held
      out), steps, train_seconds, rays_per_second (rays drawn), trained_rays_per_second
      (rays that entered the loss), occupied_fraction, nonfinite_steps
      (skipped updates), bbox_source.

    Raises:
      NonFiniteLossError: ``config.max_consecutive_nonfinite`` consecutive non-finite steps.
    """
    if scene is None:
        scene = rays.read_scene(scene_dir, holdout_every=config.holdout_every)
    os.makedirs(run_dir, exist_ok=True)
    config = dataclasses.replace(config, background=scene_background(scene.train, config))
    if grid_config is None:
        cams = scene.train.cameras
        grid_config = default_grid(max(cams.width, cams.height))
    field_config = default_field_config(scene.bbox_min, scene.bbox_max, config.field_margin, grid_config)
    eval_render_config = eval_render_config or dataclasses.replace(
        render_config, n_samples=max(render_config.n_samples, EVAL_SAMPLES_PER_RAY), sample_budget=0
    )
    run_folder.write_config(
        run_dir, scene_dir, scene, field_config=field_config, render_config=eval_render_config,
        train_render_config=render_config, occupancy_config=occupancy_config, train_config=config,
    )
    run_folder.write_cameras(run_dir, scene)

    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    state = init_state(k_init, field_config, config)
    grid = occupancy.init_grid(occupancy_config, scene.bbox_min, scene.bbox_max)
    pool = RayPool(scene.train, config.background, config.seed, config.random_background_for_hits)

    bar = training.progress_bar(range(config.steps), desc="nerf fit", enabled=progress)
    start = time.perf_counter()
    stats, samples_per_ray = {}, []
    guard = training.NonFiniteGuard(config.max_consecutive_nonfinite)
    trained_rays = 0.0  # rays that entered the loss (within the sample budget)
    for step in bar:
        key, k_step, k_occ = jax.random.split(key, 3)
        if step >= config.occupancy_start and step % config.occupancy_every == 0:
            grid = update_occupancy(
                k_occ, grid, state.params, field_config=field_config, config=occupancy_config
            )
        batch = pool.batch(config.batch_rays)
        state, stats = train_step(
            state, grid, batch, k_step,
            field_config=field_config, render_config=render_config, config=config,
        )
        trained_rays += float(stats["complete"]) * config.batch_rays
        if guard.record(bool(stats["finite"])):
            raise NonFiniteLossError(
                f"nerf fit {scene_dir}: {guard.consecutive} consecutive non-finite steps "
                f"(last: step {step}, loss {float(stats['loss'])}); checkpoints in "
                f"{os.path.join(run_dir, run_folder.CHECKPOINT_DIR)} predate them. Lower TrainConfig.lr "
                "or raise max_consecutive_nonfinite."
            )
        if step % 10 == 0 or step == config.steps - 1:
            mse = float(stats["mse"])
            bar.set_postfix(loss=f"{float(stats['loss']):.4f}", psnr=f"{psnr(mse):.2f}",
                            occ=f"{float(occupancy.occupied_fraction(grid)):.3f}",
                            spr=f"{float(stats['samples']) / config.batch_rays:.1f}")
            samples_per_ray.append(float(stats["samples"]) / config.batch_rays)
        if (config.checkpoint_every and (step + 1) % config.checkpoint_every == 0
                and step + 1 < config.steps and guard.consecutive == 0):
            run_folder.save_checkpoint(run_dir, state, grid)
    jax.block_until_ready(state.params)
    train_seconds = time.perf_counter() - start
    run_folder.save_checkpoint(run_dir, state, grid)

    held_out = scene.test if len(scene.test.cameras) else scene.train
    values, _ = evaluate_views(
        state.params, grid, held_out, field_config, eval_render_config, config.background
    )
    metrics = {
        "psnr_test": float(np.mean(values)),
        "psnr_test_views": values,
        "eval_split": "test" if len(scene.test.cameras) else "train",
        "n_train_views": len(scene.train.cameras),
        "n_test_views": len(scene.test.cameras),
        "psnr_train_batch_last": psnr(float(stats["mse"])) if stats else None,
        "steps": config.steps,
        "train_seconds": train_seconds,
        "rays_per_second": config.steps * config.batch_rays / max(train_seconds, 1e-9),
        "trained_rays_per_second": trained_rays / max(train_seconds, 1e-9),
        "occupied_fraction": float(occupancy.occupied_fraction(grid)),
        "valid_samples_per_ray_mean": float(np.mean(samples_per_ray)) if samples_per_ray else None,
        "valid_samples_per_ray_last": samples_per_ray[-1] if samples_per_ray else None,
        "nonfinite_steps": guard.total,
        "background": list(config.background),
        "bbox_source": scene.bbox_source,
    }
    run_folder.write_metrics(run_dir, metrics)
    return metrics
