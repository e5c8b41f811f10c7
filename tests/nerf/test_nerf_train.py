"""A tiny fit on the toy scene improves held-out PSNR; checkpoints restore the field."""

import json
import os

import jax
import numpy as np
import pytest

from nerfrpn_jax.nerf import hashgrid, occupancy, rays, render, train

GRID = hashgrid.HashGridConfig.from_finest(
    n_levels=8, n_features=2, log2_table_size=12, base_resolution=8, finest_resolution=128
)
RENDER = render.RenderConfig(n_candidates=64, n_samples=16, near=0.05)
OCCUPANCY = occupancy.OccupancyConfig(resolution=16)
CONFIG = train.TrainConfig(
    steps=160, batch_rays=512, occupancy_start=30, occupancy_every=10, checkpoint_every=80, lr_final=3e-3
)


@pytest.fixture(scope="module")
def fitted(toy_scene_dir, tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("run"))
    metrics = train.fit(
        toy_scene_dir, run_dir, CONFIG, grid_config=GRID, render_config=RENDER,
        occupancy_config=OCCUPANCY, progress=False,
    )
    return run_dir, metrics


def test_fit_improves_held_out_psnr(fitted, toy_scene_dir):
    run_dir, metrics = fitted
    scene = rays.read_scene(toy_scene_dir, holdout_every=CONFIG.holdout_every)
    field_config = train.default_field_config(scene.bbox_min, scene.bbox_max, CONFIG.field_margin, GRID)
    params = train.init_state(jax.random.PRNGKey(0), field_config, CONFIG).params
    grid = occupancy.init_grid(OCCUPANCY, scene.bbox_min, scene.bbox_max)
    before, _ = train.evaluate_views(params, grid, scene.test, field_config, RENDER, CONFIG.background)
    assert metrics["eval_split"] == "test" and metrics["n_test_views"] == 2
    assert metrics["psnr_test"] > np.mean(before) + 5.0, (before, metrics["psnr_test"])
    assert metrics["psnr_test"] > 18.0
    assert 0.0 < metrics["occupied_fraction"] < 1.0
    with open(os.path.join(run_dir, train.METRICS_FILE)) as f:
        assert json.load(f)["psnr_test"] == pytest.approx(metrics["psnr_test"])


def test_checkpoint_restores_the_fitted_field(fitted, toy_scene_dir):
    run_dir, metrics = fitted
    run = train.load_run(run_dir)
    assert run.step == CONFIG.steps
    assert sorted(os.listdir(os.path.join(run_dir, train.CHECKPOINT_DIR))) == ["160", "80"]
    scene = rays.read_scene(toy_scene_dir, holdout_every=CONFIG.holdout_every)
    values, _ = train.evaluate_views(
        run.params, run.grid, scene.test, run.field_config, run.render_config, CONFIG.background
    )
    np.testing.assert_allclose(values, metrics["psnr_test_views"], atol=1e-3)


def test_load_run_rejects_a_non_run_folder(tmp_path):
    with pytest.raises(ValueError, match="not a run folder"):
        train.load_run(str(tmp_path))
