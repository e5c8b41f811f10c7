"""A tiny fit on the toy scene improves held-out PSNR; checkpoints restore the field; the step,
losses, ray pool and defaults of the fit."""

import json
import os

import jax
import numpy as np
import pytest

from nerfrpn_jax.nerf import (
    fit,
    fit_config,
    hashgrid,
    losses,
    occupancy,
    rays,
    render,
    run_folder,
    step,
)
from nerfrpn_jax.nerf.ray_pool import RayPool, scene_background
from nerfrpn_jax.training import NonFiniteLossError

GRID = hashgrid.HashGridConfig.from_finest(
    n_levels=8, n_features=2, log2_table_size=12, base_resolution=8, finest_resolution=128
)
RENDER = render.RenderConfig(n_candidates=64, n_samples=16, near=0.05)
OCCUPANCY = occupancy.OccupancyConfig(resolution=16, initial_density=8.0)  # empties within the 160 steps
CONFIG = fit_config.TrainConfig(
    steps=160, batch_rays=512, occupancy_start=30, occupancy_every=10, checkpoint_every=80, lr_final=3e-3
)


@pytest.fixture(scope="module")
def fitted(toy_scene_dir, tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("run"))
    metrics = fit.fit(
        toy_scene_dir, run_dir, CONFIG, grid_config=GRID, render_config=RENDER,
        occupancy_config=OCCUPANCY, progress=False,
    )
    return run_dir, metrics


def test_fit_improves_held_out_psnr(fitted, toy_scene_dir):
    run_dir, metrics = fitted
    scene = rays.read_scene(toy_scene_dir, holdout_every=CONFIG.holdout_every)
    field_config = fit_config.default_field_config(scene.bbox_min, scene.bbox_max, CONFIG.field_margin, GRID)
    params = step.init_state(jax.random.PRNGKey(0), field_config, CONFIG).params
    grid = occupancy.init_grid(OCCUPANCY, scene.bbox_min, scene.bbox_max)
    before, _ = fit.evaluate_views(params, grid, scene.test, field_config, RENDER, CONFIG.background)
    assert metrics["eval_split"] == "test" and metrics["n_test_views"] == 2
    assert metrics["psnr_test"] > np.mean(before) + 5.0, (before, metrics["psnr_test"])
    assert metrics["psnr_test"] > 18.5
    assert 0.0 < metrics["occupied_fraction"] < 1.0
    with open(os.path.join(run_dir, run_folder.METRICS_FILE)) as f:
        assert json.load(f)["psnr_test"] == pytest.approx(metrics["psnr_test"])


def test_checkpoint_restores_the_fitted_field(fitted, toy_scene_dir):
    run_dir, metrics = fitted
    run = run_folder.load_run(run_dir)
    assert run.step == CONFIG.steps
    assert sorted(os.listdir(os.path.join(run_dir, run_folder.CHECKPOINT_DIR))) == ["160", "80"]
    scene = rays.read_scene(toy_scene_dir, holdout_every=CONFIG.holdout_every)
    values, _ = fit.evaluate_views(
        run.params, run.grid, scene.test, run.field_config, run.render_config, CONFIG.background
    )
    np.testing.assert_allclose(values, metrics["psnr_test_views"], atol=1e-3)


def test_load_run_rejects_a_non_run_folder(tmp_path):
    with pytest.raises(ValueError, match="not a run folder"):
        run_folder.load_run(str(tmp_path))


def test_depth_window_loss_counts_interval_overlap():
    t = np.array([[1.0, 2.0, 3.0]], np.float32)
    samples = render.Samples(t, np.full_like(t, 0.2), np.ones_like(t, bool))
    w = np.array([[0.0, 0.9, 0.1]], np.float32)
    # Window 2 -+ 0.05 covers half of sample 1's interval [1.9, 2.1].
    loss = losses.depth_window_loss(w, samples, np.array([2.0], np.float32), 0.05)
    np.testing.assert_allclose(np.asarray(loss), [1 - 0.9 * 0.5], rtol=1e-6)
    loss = losses.depth_window_loss(w, samples, np.array([2.0], np.float32), 0.5)
    np.testing.assert_allclose(np.asarray(loss), [0.1], rtol=1e-5)
    loss = losses.depth_window_loss(w, samples, np.array([5.0], np.float32), 0.5)
    np.testing.assert_allclose(np.asarray(loss), [1.0])


def test_background_is_the_median_colour_of_misses(toy_scene_dir):
    scene = rays.read_scene(toy_scene_dir)
    posed = scene.train
    rgb = posed.rgb.copy()
    rgb[posed.depth == 0] = [0.2, 0.4, 0.6]
    posed = rays.PosedImages(posed.cameras, rgb, None, posed.depth)
    np.testing.assert_allclose(scene_background(posed, CONFIG), [0.2, 0.4, 0.6], atol=1e-6)
    fixed = rays.PosedImages(posed.cameras, rgb, None, None)
    assert scene_background(fixed, CONFIG) == CONFIG.background


def test_ray_pool_backgrounds(toy_scene_dir):
    scene = rays.read_scene(toy_scene_dir)
    pool = RayPool(scene.train, (0.2, 0.4, 0.6), seed=0, random_background_for_hits=True)
    batch = pool.batch(4096)
    miss = batch["depth"] <= 0
    assert miss.any() and (~miss).any()
    np.testing.assert_allclose(batch["background"][miss], np.tile([0.2, 0.4, 0.6], (miss.sum(), 1)), atol=1e-7)
    assert batch["background"][~miss].std(axis=0).min() > 0.2  # uniform random colours
    again = RayPool(scene.train, (0.2, 0.4, 0.6), seed=0, random_background_for_hits=True).batch(4096)
    np.testing.assert_array_equal(again["background"], batch["background"])  # seeded


def test_a_non_finite_step_changes_nothing_but_the_step(toy_scene_dir):
    scene = rays.read_scene(toy_scene_dir, holdout_every=CONFIG.holdout_every)
    field_config = fit_config.default_field_config(scene.bbox_min, scene.bbox_max, CONFIG.field_margin, GRID)
    state = step.init_state(jax.random.PRNGKey(0), field_config, CONFIG)
    grid = occupancy.init_grid(OCCUPANCY, scene.bbox_min, scene.bbox_max)
    batch = RayPool(scene.train, CONFIG.background, 0).batch(256)
    kwargs = dict(field_config=field_config, render_config=RENDER, config=CONFIG)
    good, stats = step.train_step(
        jax.tree.map(np.array, state), grid, batch, jax.random.PRNGKey(1), **kwargs
    )
    assert bool(stats["finite"])
    assert not np.allclose(np.asarray(good.params["hash"]), np.asarray(state.params["hash"]))
    poisoned = dict(batch, rgb=np.full_like(batch["rgb"], np.nan))
    before = jax.tree.map(np.array, state)
    after, stats = step.train_step(
        jax.tree.map(np.array, state), grid, poisoned, jax.random.PRNGKey(1), **kwargs
    )
    assert not bool(stats["finite"])
    assert int(after.step) == int(before.step) + 1
    for new, old in zip(jax.tree.leaves((after.params, after.opt_state)), jax.tree.leaves((before.params, before.opt_state))):
        np.testing.assert_array_equal(np.asarray(new), np.asarray(old))


def test_fit_stops_after_consecutive_non_finite_steps(toy_scene_dir, tmp_path):
    config = fit_config.TrainConfig(
        steps=40, batch_rays=256, lr=float("nan"), max_consecutive_nonfinite=5, checkpoint_every=0
    )
    with pytest.raises(NonFiniteLossError, match="5 consecutive non-finite steps"):
        fit.fit(
            toy_scene_dir, str(tmp_path / "run"), config, grid_config=GRID, render_config=RENDER,
            occupancy_config=OCCUPANCY, progress=False,
        )


@pytest.mark.parametrize("side, finest", [(24, 256), (128, 256), (200, 512), (300, 1024), (800, 2048), (4000, 2048)])
def test_default_grid_matches_the_finest_level_to_the_images(side, finest):
    grid = fit_config.default_grid(side)
    assert grid.n_levels == 16 and grid.log2_table_size == 16 and grid.base_resolution == 16
    assert grid.per_level_scale == pytest.approx((finest / 16) ** (1 / 15))


def test_the_step_vmaps_over_scenes(toy_scene_dir):
    """`apply_step` vmapped over two (state, grid, batch, key) equals two separate steps."""
    scene = rays.read_scene(toy_scene_dir, holdout_every=CONFIG.holdout_every)
    field_config = fit_config.default_field_config(scene.bbox_min, scene.bbox_max, CONFIG.field_margin, GRID)
    # The configs and batch size of the non-finite test: the single-scene step compiles once.
    kwargs = {"field_config": field_config, "render_config": RENDER, "config": CONFIG}
    states = [jax.tree.map(np.array, step.init_state(jax.random.PRNGKey(i), field_config, CONFIG))
              for i in (0, 1)]
    grid = occupancy.init_grid(OCCUPANCY, scene.bbox_min, scene.bbox_max)
    pool = RayPool(scene.train, CONFIG.background, 0)
    batches = [pool.batch(256), pool.batch(256)]
    keys = [jax.random.PRNGKey(5), jax.random.PRNGKey(6)]
    stack = lambda *trees: jax.tree.map(lambda *x: np.stack(x), *trees)  # noqa: E731
    many, many_stats = jax.jit(jax.vmap(lambda s, g, b, k: step.apply_step(s, g, b, k, **kwargs)))(
        stack(*states), stack(grid, grid), stack(*batches), stack(*keys)
    )
    for i in (0, 1):
        one, one_stats = step.train_step(
            jax.tree.map(np.array, states[i]), grid, batches[i], keys[i], **kwargs
        )
        assert bool(one_stats["finite"]) and "depth_window" in one_stats
        np.testing.assert_allclose(float(many_stats["loss"][i]), float(one_stats["loss"]), rtol=1e-5)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(many)):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=1e-4, atol=1e-6)
